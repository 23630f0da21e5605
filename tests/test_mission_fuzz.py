"""Property-based mission fuzzing: schema-guided mutations of the demo and a synthetic mission, through
``rephoto mission validate`` in-process. Validity is decided by the mutation's construction and
cross-checked with jsonschema against missions/mission.schema.json (``fuzz_mission.oracle``), never by
rephoto's own validator."""

import contextlib
import io
import textwrap

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rephoto import cli
from rephoto.bench import fuzz_mission as fm
from rephoto.mission import MissionError, load_mission


def validate(*paths) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = cli.main(["mission", "validate", *map(str, paths)])
    return status, out.getvalue(), err.getvalue()


@settings(derandomize=True, deadline=None, max_examples=250, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(fm.KINDS), base=st.sampled_from(sorted(fm.bases())), rnd=st.randoms(use_true_random=False))
def test_fuzzed_missions_are_refused_with_file_line_and_field_or_accepted(tmp_path_factory, kind, base, rnd):
    case = fm.mutate(base, kind, rnd)
    assert fm.oracle(case) is None, "the mutator and jsonschema disagree"
    path = tmp_path_factory.mktemp("fuzz") / "m.yaml"
    path.write_bytes(case.data)
    status, out, err = validate(path)
    assert fm.check(case, str(path), status, out, err) == []


@pytest.mark.parametrize("kind", fm.KINDS)
def test_every_mutation_kind_is_judged_like_jsonschema_or_by_construction(kind):
    import random

    rnd = random.Random(7)
    cases = [fm.mutate(base, kind, rnd) for base in sorted(fm.bases())]
    assert all(c.valid == (kind in fm.VALID_KINDS) for c in cases)
    assert [fm.oracle(c) for c in cases] == [None] * len(cases)


BAD = textwrap.dedent(
    """\
    schema_version: true
    name: x
    site: {kind: sim, name: indoor}
    targets:
      - {id: a, viewpoint: gauge_1, bogus: 1}
    safety:
      max_speed_m_s: "2"
    name: y
    """
)


def test_validate_lists_every_error_sorted_by_line_and_checks_every_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    good = fm.DEMOS[0]
    status, out, err = validate(bad, good, empty)
    assert status == 2
    lines = err.splitlines()
    assert lines[:4] == [
        f"{bad}:1: schema_version: Input should be 1, got True",
        f"{bad}:5: targets.0.bogus: unknown key",
        f"{bad}:7: safety.max_speed_m_s: Input should be a valid number",
        f"{bad}:8: name: duplicate key (first at line 2)",
    ]
    assert lines[4].startswith(f"{empty}: the file is empty") and len(lines) == 5
    assert f"{good}: ok" in out and "Traceback" not in err


def test_load_mission_raises_the_same_full_list(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD)
    with pytest.raises(MissionError) as e:
        load_mission(bad, check_files=False)
    assert len(e.value.errors) == 4 and str(e.value) == "\n".join(e.value.errors)


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("x: " + "[" * 5000 + "]" * 5000 + "\n", r"m.yaml:1: malformed YAML: nested deeper than 64"),
        ("name: " + "9" * 5000 + "\n", r"m.yaml:1: name: number too long \(5000 characters\)"),
        ("a: 1\nb: \x07\n", r"m.yaml:2: malformed YAML: unacceptable character"),
        ("a: &a [1, 2, 3, 4, 5, 6, 7, 8, 9]\n" + "".join(f"b{i}: &b{i} [{', '.join([f'*{p}'] * 9)}]\n"
                                      for i, p in enumerate(["a"] + [f"b{j}" for j in range(8)])),
         r"m.yaml:1: \(top level\): more than 100000 values"),
    ],
    ids=["deep", "huge-int", "control-char", "alias-bomb"],
)
def test_yaml_that_crashed_or_hid_its_line_is_refused_with_the_line(tmp_path, text, expect):
    path = tmp_path / "m.yaml"
    path.write_text(text)
    with pytest.raises(MissionError, match=expect):
        load_mission(path, check_files=False)


def test_a_byte_that_is_not_utf8_names_its_line(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_bytes(b"schema_version: 1\nname: \xff\n")
    status, _, err = validate(path)
    assert status == 2 and f"{path}:2: not UTF-8 text (byte 0xff)" in err


def test_a_recursive_alias_is_refused_with_its_line(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text("schema_version: 1\nname: &a [x, *a]\n")
    with pytest.raises(MissionError, match=r"m.yaml:2: name(\.1)+: nested deeper than 64 levels through aliases"):
        load_mission(path, check_files=False)


def test_fuzz_benchmark_writes_counts_per_kind_and_no_failures(tmp_path):
    import argparse
    import json

    from rephoto.bench import fuzz

    def add(parent, name, fn, help):
        sp = parent.add_parser(name, help=help)
        sp.set_defaults(func=fn)
        return sp

    sub = argparse.ArgumentParser().add_subparsers()
    args = fuzz.add_parser(sub, add).parse_args(["--missions", "60", "--no-inputs", "--out", str(tmp_path)])
    config = fuzz.FuzzConfig(missions=args.missions, inputs=not args.no_inputs)
    report = json.loads(fuzz.main(config, tmp_path).read_text())
    assert sum(r["cases"] for r in report["rows"]) == 60 and {r["kind"] for r in report["rows"]} == set(fm.KINDS)
    assert report["failures"] == [] and report["refused_correctly_pct"] == 100.0
    assert "| duplicate_key | refused |" in (tmp_path / "fuzz.md").read_text()
