"""The command line loads what it runs: building the parser imports no benchmark (nor torch, OpenCV or
pycolmap), and the benchmarks that define their own options are loaded when chosen, with every flag."""

import argparse
import importlib
import subprocess
import sys
import textwrap

import pytest

from rephoto.cli import build_parser
from rephoto.cli._common import add
from rephoto.cli.bench import LAZY_BENCHES

HEAVY = "[m for m in sys.modules if m.startswith('rephoto.bench') or m in ('torch', 'cv2', 'pycolmap')]"


def python(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_building_the_parser_imports_no_benchmark_torch_cv2_or_pycolmap():
    out = python(f"import sys; from rephoto.cli import build_parser; build_parser(); print({HEAVY})")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_help_exits_0_and_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "rephoto.cli", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for command in ("sim", "drone", "map", "localize", "align", "train", "mission", "log", "bench", "report",
                    "patrol", "fly", "demo"):
        assert command in out.stdout


def test_patrol_on_a_mission_it_refuses_imports_no_benchmark(tmp_path):
    bad = tmp_path / "m.yaml"
    bad.write_text("schema_version: 1\nname: x\n")
    code = textwrap.dedent("""\
        import sys
        from rephoto.cli import main
        status = main(sys.argv[1:])
        print(status, [m for m in sys.modules if m.startswith('rephoto.bench')])""")
    out = python(code, "patrol", "--mission", str(bad), "--data", str(tmp_path / "data"))
    assert out.stdout.strip() == "2 []", out.stderr
    assert "site: Field required" in out.stderr


@pytest.mark.parametrize("name", sorted(LAZY_BENCHES))
def test_a_lazy_bench_parses_its_own_options_and_help_as_its_module_registers_them(name):
    module_name, help = LAZY_BENCHES[name]
    module = importlib.import_module(module_name)
    own = module.add_parser(argparse.ArgumentParser(prog="rephoto bench").add_subparsers(), add)
    bench = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["bench"]
    subs = next(a for a in bench._actions if isinstance(a, argparse._SubParsersAction))
    listed = {a.dest: a.help for a in subs._choices_actions}
    assert listed[name] == help == own.description  # `rephoto bench --help` lists it without loading it
    lazy = subs.choices[name]
    assert lazy.prog == own.prog and lazy.format_help() == own.format_help()  # the help loads the module
    assert sorted(o for a in lazy._actions for o in a.option_strings) == \
        sorted(o for a in own._actions for o in a.option_strings)
    assert lazy.get_default("func") is own.get_default("func")


def test_a_lazy_bench_is_parsed_with_its_flags_and_shows_them_in_its_help():
    from rephoto.bench import fuzz

    args = build_parser().parse_args(["bench", "fuzz", "--missions", "5", "--no-inputs"])
    assert args.func is fuzz.cmd and args.missions == 5 and args.no_inputs
    out = subprocess.run([sys.executable, "-m", "rephoto.cli", "bench", "faults", "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "--fs-gcs-timeout" in out.stdout and "--quick" in out.stdout, out.stderr
