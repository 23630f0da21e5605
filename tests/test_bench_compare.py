"""``rephoto bench compare``: runs paired by trial seed and mode, their ratios, and bad input refused in one line."""

import json
import math

import numpy as np
import pytest

from rephoto.bench import compare as cmp
from rephoto.cli import main
from rephoto.errors import ConfigError


def _trials(method, e_kpa, compute, seed0=100, ok=None):
    rng = np.random.default_rng(3)
    lights = ("overcast", "shadow")
    return [{"trial_seed": seed0 + i, "mode": "capture", "site": ("indoor", "yard")[i % 2],
             "lighting_current": lights[i // 2 % 2], "method": method, "autopilot": "rephoto",
             "e_kpa_true": e, "success_true": True if ok is None else ok[i], "success": True,
             "pos_err_m": 0.01 + 0.001 * i, "rot_err_deg": float(rng.uniform(0, 0.1)),
             "time_to_capture_s": 20.0 + i, "compute_s_per_iter": compute}
            for i, e in enumerate(e_kpa)]


def _write(path, trials):
    path.write_text(json.dumps({"trials": trials}))
    return path


def test_pairs_by_seed_and_gives_ratios_per_group():
    base = _trials("dis", [1.0, 2.0, 1.0, 4.0], 0.2)
    cand = _trials("kadfp", [2.0, 2.0, 0.5, 2.0], 0.3, ok=[True, True, True, False])
    cand = [cand[2], cand[0], cand[3], cand[1]]  # pairing does not lean on order
    rows = cmp.compare(base, cand, by="lighting")
    assert [r["lighting"] for r in rows] == ["overcast", "shadow", "all"]
    over, shadow, every = rows
    assert over["pairs"] == 2 and over["dis_mean_e_kpa_true"] == 1.5 and over["kadfp_mean_e_kpa_true"] == 2.0
    assert over["paired_median_ratio"] == pytest.approx(1.5)  # ratios 2.0 and 1.0
    assert shadow["paired_median_ratio"] == pytest.approx(0.5)  # 0.5 and 0.5
    assert shadow["kadfp_success"] == "1 / 2" and shadow["dis_success"] == "2 / 2"
    assert every["mean_ratio"] == pytest.approx(6.5 / 8.0)
    assert every["compute_ratio"] == pytest.approx(1.5)
    assert every["dis_median_cm"] == pytest.approx(1.15)


def test_unpaired_trials_are_left_out_and_no_common_trial_is_refused():
    base = _trials("dis", [1.0, 2.0], 0.2)
    cand = _trials("kadfp", [3.0, 3.0], 0.3, seed0=101)  # only seed 101 is in both
    (row,) = cmp.compare(base, cand, by="site")
    assert row["site"] == "yard" and row["pairs"] == 1 and row["paired_median_ratio"] == pytest.approx(1.5)
    with pytest.raises(ConfigError, match="share no trial"):
        cmp.compare(base, _trials("kadfp", [1.0], 0.3, seed0=500))


def test_rows_without_a_seed_are_left_out_of_a_run(tmp_path):
    trials = _trials("dis", [1.0, 2.0], 0.2) + [{"mode": "stage1", "site": "indoor", "e_kpa_true": 9.0}]
    loaded = cmp.load_trials(_write(tmp_path / "a.json", trials))
    assert [t["mode"] for t in loaded] == ["capture", "capture"]


def test_labels_name_what_tells_the_runs_apart():
    a, b = _trials("dis", [1.0], 0.2), _trials("dis", [1.0], 0.2)
    for t in b:
        t["autopilot"] = "ardupilot"
    assert cmp.labels(a, b) == ("rephoto", "ardupilot")
    assert cmp.labels(a, a) == ("baseline", "candidate")


def test_basin_runs_read_their_own_fields():
    base = [{"trial_seed": 1, "mode": "capture", "level_px": 50.0, "e_kpa_true": 2.0, "success": True,
             "time_s": 30.0, "pos_err_m": 0.02, "rot_err_deg": 0.1, "method": "dis"}]
    cand = [{**base[0], "e_kpa_true": 1.0, "time_s": 40.0, "method": "kadfp"}]
    (row,) = cmp.compare(base, cand, by="level")
    assert row["level"] == 50.0 and row["kadfp_median_to_capture_s"] == 40.0 and row["paired_median_ratio"] == 0.5
    assert math.isnan(row["compute_ratio"])  # basin records no compute per look


def test_cli_writes_json_and_markdown(tmp_path, capsys):
    a = _write(tmp_path / "a.json", _trials("dis", [1.0, 2.0], 0.2))
    b = _write(tmp_path / "b.json", _trials("kadfp", [1.0, 1.0], 0.4))
    assert main(["bench", "compare", str(a), str(b), "--by", "lighting", "--out", str(tmp_path / "out")]) == 0
    data = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert data["names"] == ["dis", "kadfp"] and data["unpaired_trials"] == 0
    assert data["rows"][0]["compute_ratio"] == pytest.approx(2.0)
    assert "kadfp / dis" in capsys.readouterr().out


@pytest.mark.parametrize("content, why", [
    (None, "cannot read"),
    ("not json", "cannot read"),
    (json.dumps({"rows": []}), "no trials with seeds"),
    (json.dumps({"trials": [{"mode": "capture"}]}), "no trials with seeds"),
])
def test_bad_input_is_one_line_and_exit_2(content, why, tmp_path, capsys):
    good = _write(tmp_path / "good.json", _trials("dis", [1.0], 0.2))
    bad = tmp_path / "bad.json"
    if content is not None:
        bad.write_text(content)
    assert main(["bench", "compare", str(good), str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and "bad.json" in err[0], err
    assert not (tmp_path / "out").exists()
