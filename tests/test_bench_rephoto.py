"""``rephoto bench rephoto``: configuration, mode plans, tables and output files (no simulator here)."""

import json
import math

import pytest

from rephoto.bench import rephoto as bench
from rephoto.errors import ConfigError


def _trial(site, mode, e, ok, pos=0.03, rot=0.1, it=5, **kw):
    kw.setdefault("e_kpa_ref", e + 0.5)  # the reference method's reading of the same photo
    kw.setdefault("e_kpa_true", e + 1.0)  # the ground truth's: not what the loop read
    kw.setdefault("success_true", ok and e + 1.0 < 5.0)
    return {"site": site, "mode": mode, "trial": 0, "e_kpa_stage1": 9.0, "e_kpa_final": e, "success": ok,
            "pos_err_m": pos, "rot_err_deg": rot, "iterations": it, "flight_s": 20.0, "compute_s_per_iter": 0.5,
            "method": "dis", "controller": "interleaved", **kw}


def test_config_rejects_unknown_modes_and_empty_trials():
    with pytest.raises(ConfigError, match="unknown modes"):
        bench.RephotoBenchConfig(modes=("full", "raft"))
    with pytest.raises(ConfigError, match="trials"):
        bench.RephotoBenchConfig(trials={"indoor": 0})
    assert bench.QUICK.modes == ("stage1", "full") and min(bench.QUICK.trials.values()) >= 3
    assert bench.RephotoBenchConfig().trials == {"indoor": 12, "yard": 7, "campus": 5}


def test_mode_plans_follow_the_checkpoints_given():
    cfg = bench.RephotoBenchConfig()
    assert bench.mode_config("cnn_encoder", "indoor", cfg) is None
    assert bench.mode_config("no_kp_loss", "indoor", cfg) is None
    rc, method = bench.mode_config("full", "indoor", cfg)
    assert method == "dis" and rc.controller == "interleaved" and rc.interleaved.interleave
    assert rc.interleaved.theta == 5.0
    rc, _ = bench.mode_config("no_interleave", "yard", cfg)
    assert not rc.interleaved.interleave and rc.interleaved.theta == 10.0
    assert bench.mode_config("6dof", "indoor", cfg)[0].controller == "6dof"
    with_ckpt = bench.RephotoBenchConfig(checkpoints={"kadfp": "a.pt", "kadfp_cnn": "b.pt"})
    rc, method = bench.mode_config("full", "indoor", with_ckpt)
    assert method == "kadfp" and str(rc.checkpoint) == "a.pt"
    rc, method = bench.mode_config("cnn_encoder", "indoor", with_ckpt)
    assert method == "kadfp" and str(rc.checkpoint) == "b.pt"


def test_tables_average_per_site_and_mode_and_mark_skipped_rows():
    trials = [_trial("indoor", "full", 2.0, True), _trial("indoor", "full", 4.0, False, pos=0.09),
              _trial("indoor", "stage1", 8.0, False), _trial("yard", "full", math.nan, False),
              {"site": "indoor", "mode": "cnn_encoder", "skipped": True, "reason": "needs --checkpoint kadfp_cnn=PATH"}]
    t = bench.tables(trials, ["indoor", "yard"], ("stage1", "full", "cnn_encoder"))
    rows = {(r["site"], r["mode"]): r for r in t["table1"]}
    full = rows[("indoor", "full")]
    assert full["trials"] == 2 and full["mean_e_kpa"] == pytest.approx(3.0) and full["success_pct"] == 50.0
    assert full["median_pos_cm"] == pytest.approx(6.0)
    assert full["mean_e_kpa_true"] == pytest.approx(4.0) and full["success_true_pct"] == 50.0  # the truth's own
    assert rows[("indoor", "stage1")]["mean_e_kpa"] == 8.0
    assert math.isnan(rows[("yard", "full")]["mean_e_kpa"]) and rows[("yard", "full")]["trials"] == 1
    t2 = {(r["site"], r["mode"]): r for r in t["table2"]}
    assert t2[("all", "full")]["trials"] == 3
    assert t2[("indoor", "cnn_encoder")]["trials"] == 0 and "checkpoint" in t2[("indoor", "cnn_encoder")]["note"]
    assert ("indoor", "stage1") not in t2


def test_trials_under_several_patrol_lightings_get_a_row_per_lighting_over_all_sites():
    trials = [_trial("indoor", "capture", 1.0, True, lighting_current="shadow"),
              _trial("yard", "capture", 3.0, True, lighting_current="shadow"),
              _trial("yard", "capture", 2.0, False, lighting_current="overcast"),
              _trial("yard", "stage1", 9.0, False, lighting_current="overcast")]
    rows = {r["lighting"]: r for r in bench.tables(trials, ["indoor", "yard"], ("stage1", "capture"))["lightings"]}
    assert set(rows) == {"shadow", "overcast"} and rows["shadow"]["trials"] == 2
    assert rows["shadow"]["mean_e_kpa_true"] == pytest.approx(3.0) and rows["overcast"]["success_pct"] == 0.0
    one = [dict(t, lighting_current="dusk") for t in trials]
    assert bench.tables(one, ["indoor", "yard"], ("stage1", "capture"))["lightings"] == []  # one lighting: none


def test_run_writes_trials_tables_and_markdown(tmp_path, monkeypatch):
    def fake_site(site, work, out_dir, config):
        return [_trial(site, "full", 1.5, True), _trial(site, "stage1", 6.0, False)]

    monkeypatch.setattr(bench, "bench_site", fake_site)
    out = tmp_path / "out"
    res = bench.run(out, sites=["indoor"], quick=True, json_out=tmp_path / "r.json", work_dir=tmp_path / "w")
    d = json.loads((tmp_path / "r.json").read_text())
    assert set(d) >= {"trials", "tables", "conditions"} and len(d["trials"]) == 2
    assert json.dumps(res["tables"], sort_keys=True) == json.dumps(d["tables"], sort_keys=True)
    assert d["conditions"] == "calm" and "targets (calm)" in d["targets"]
    assert set(d["tables"]) == {"table1", "table2", "lightings"} and d["tables"]["lightings"] == []  # one lighting
    md = (out / "rephoto.md").read_text()
    assert "Table I" in md and "Table II" in md and "By patrol lighting" not in md
    assert "| indoor | full | 1 | 2.5 | 2.5 | 100 | 1.5 | 1.5 | 2 |" in md
    assert json.loads((out / "rephoto.json").read_text())["trials"][0]["site"] == "indoor"
    with pytest.raises(ConfigError, match="unknown sites"):
        bench.run(out, sites=["moon"], quick=True)


def test_cli_refuses_a_bad_checkpoint_name_in_one_line(capsys):
    from rephoto.cli import main

    assert main(["bench", "rephoto", "--quick", "--checkpoint", "raft=x.pt", "--out", "/nonexistent/x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rephoto: error: --checkpoint") and err.count("\n") == 1
    assert main(["bench", "rephoto", "--quick", "--modes", "full,raft", "--out", "/nonexistent/x"]) == 2


def test_patrol_lightings_are_checked_and_set_every_site_against_noon_targets(capsys, monkeypatch):
    from rephoto.cli import main

    assert main(["bench", "rephoto", "--quick", "--lightings", "dusk,sunset", "--out", "/nonexistent/x"]) == 2
    err = capsys.readouterr().err
    assert "unknown lightings ['sunset']" in err and err.count("\n") == 1
    with pytest.raises(ConfigError, match="at least one lighting"):
        bench.RephotoBenchConfig(current_lightings={"indoor": ()})
    seen = {}
    monkeypatch.setattr(bench, "run", lambda out, **kw: seen.update(kw) or (_ for _ in ()).throw(SystemExit(0)))
    with pytest.raises(SystemExit):
        main(["bench", "rephoto", "--quick", "--lightings", "shadow,white_balance", "--out", "/nonexistent/x"])
    config = seen["config"]
    assert config.current_lightings == dict.fromkeys(bench.SITES, ("shadow", "white_balance"))
    assert config.target_lightings == ("noon",)


def test_the_reference_method_scores_every_final_photo():
    from types import SimpleNamespace

    import numpy as np

    from rephoto.errors import RephotoError

    img = np.zeros((8, 8, 3), np.uint8)
    two = SimpleNamespace(keyflow=np.array([[0, 0, 3, 4], [1, 1, 1, 1]], np.float32), e_kpa=2.5)

    def fails(t, c):
        raise RephotoError("no flow")

    assert bench.reference_e_kpa(lambda t, c: two, img, img) == 2.5
    assert math.isnan(bench.reference_e_kpa(lambda t, c: two, img, None))  # no photo: nothing to score
    assert math.isnan(bench.reference_e_kpa(fails, img, img))
    none = SimpleNamespace(keyflow=np.zeros((0, 4), np.float32), e_kpa=0.0)
    assert math.isnan(bench.reference_e_kpa(lambda t, c: none, img, img))  # no key flow is not 0 px


class _Truth:
    """The truth channel of a vehicle whose estimate is 0.8 m north and 0.3 m east of it, heading 2° right."""

    def state(self):
        return {"position_ned": [10.0, 0.0, -2.0], "est_position_ned": [10.8, 0.3, -2.1],
                "yaw": 0.5, "est_yaw": 0.5 + math.radians(2.0)}


def test_a_transit_start_ends_where_the_estimate_is_wrong_by_its_error():
    import numpy as np

    from rephoto.bench.rephoto_flight import transit_end

    viewpoint = (np.array([3.0, 4.0, -1.5]), 1.0, -0.1)
    p, yaw, pitch = transit_end(_Truth(), viewpoint)
    assert np.allclose(p, [2.2, 3.7, -1.4]) and yaw == pytest.approx(1.0 - math.radians(2.0)) and pitch == -0.1
    # an end inside the site's geometry is pulled toward the viewpoint until it is clear
    near, _, _ = transit_end(_Truth(), viewpoint, clear=lambda q: np.linalg.norm(q - viewpoint[0]) < 0.5)
    assert 0.0 < np.linalg.norm(near - viewpoint[0]) < 0.5


def test_the_start_kind_is_checked_and_transit_is_the_default():
    assert bench.RephotoBenchConfig().start == "transit"
    with pytest.raises(ConfigError, match="--start is transit or near"):
        bench.RephotoBenchConfig(start="far")


class _Reseeding(_Truth):
    """A truth channel that records what the bench asks of it, in order."""

    def __init__(self):
        self.calls = []

    def reseed(self, seed):
        self.calls.append(("reseed", seed))

    def state(self):
        self.calls.append(("state",))
        return super().state()

    def teleport(self, p, yaw, pitch):
        self.calls.append(("teleport",))


def test_each_trial_draws_its_own_seed_before_its_start_is_read():
    from types import SimpleNamespace

    import numpy as np

    from rephoto.bench.rephoto_flight import place, trial_seed

    cfg = bench.RephotoBenchConfig()
    seeds = {trial_seed(cfg, "yard", "dusk", "paper", t, m) for t in range(5) for m in ("full", "capture")}
    assert len(seeds) == 10  # every trial and mode its own
    assert trial_seed(cfg, "yard", "dusk", "paper", 1, "full") == trial_seed(cfg, "yard", "dusk", "paper", 1, "full")
    assert trial_seed(bench.RephotoBenchConfig(seed=1), "yard", 1) != trial_seed(cfg, "yard", 1)
    truth = _Reseeding()
    drone = SimpleNamespace(hover=lambda: None)
    place(drone, truth, (np.zeros(3), 0.0, 0.0), cfg, settle_s=0.0, seed=42)
    assert truth.calls == [("reseed", 42), ("state",), ("teleport",)]  # the start's error is the trial's own
