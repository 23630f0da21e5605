"""A patrol's settings in one place (rephoto.settings): the mission's ``rephotography:`` section reaches the
flight, ``rephoto bench rephoto`` flies the configuration a patrol flies, and ``rephoto config show`` says
every value and where it came from."""

import json
from dataclasses import replace

import pytest

from rephoto import settings
from rephoto.bench import rephoto as bench
from rephoto.cli import main
from rephoto.mission import MissionError, load_mission
from rephoto.patrol import PatrolConfig, patrol_config

BASE = """\
schema_version: 1
name: settings
site: {kind: sim, name: SITE}
targets:
  - {id: t1, sim_pose: {x: 0, y: 0, z: -1}}
"""
SECTION = """\
rephotography:
  method: sift
  theta_px: 7
  controller: interleaved
  capture_on_alignment: false
  max_iterations: 9
  budget_s: 40
  stage1_iterations: 4
  stage1_budget_s: 20
  settle_s: 0.1
"""


def _mission(tmp_path, text=BASE, site="indoor", name="m.yaml"):
    p = tmp_path / name
    p.write_text(text.replace("SITE", site))
    return p


def test_the_mission_section_is_what_the_patrol_flies(tmp_path):
    rc = patrol_config(load_mission(_mission(tmp_path, BASE + SECTION))).rephoto
    assert (rc.method, rc.controller, rc.capture.enabled) == ("sift", "interleaved", False)
    assert rc.interleaved.theta == 7.0 and (rc.max_iterations, rc.budget_wall_s, rc.settle_s) == (9, 40.0, 0.1)
    assert (rc.coarse.max_iterations, rc.coarse.budget_wall_s) == (4, 20.0)
    assert rc.capture_timeout_s == PatrolConfig().camera_timeout_s  # one still timeout, the patrol's


def test_theta_defaults_by_site_kind_the_papers_5_and_10_px(tmp_path):
    assert patrol_config(load_mission(_mission(tmp_path))).rephoto.interleaved.theta == 5.0
    assert patrol_config(load_mission(_mission(tmp_path, site="yard"))).rephoto.interleaved.theta == 10.0
    real = "schema_version: 1\nname: r\nsite: {kind: real, name: r, map_dir: m, INDOOR}\n" \
           "targets: [{id: t1, photo: a.jpg}]\nsafety: {geofence: {min_ned: [-1, -1, -3], max_ned: [1, 1, 0]}}\n"
    for indoor, theta in (("indoor: true", 5.0), ("indoor: false", 10.0)):
        m = load_mission(_mission(tmp_path, real.replace("INDOOR", indoor)), check_files=False)
        assert settings.rephoto_config(m.rephotography, indoor=settings.site_indoor(m)).interleaved.theta == theta


@pytest.mark.parametrize("lines, line, field, why", [
    ("  method: kadfp\n", 6, "rephotography", "needs checkpoint"),
    ("  method: kadfp\n  checkpoint: nope.pt\n", 8, "rephotography.checkpoint", "weights not found"),
    ("  checkpoint: a.pt\n", 6, "rephotography", "is for method kadfp"),
    ("  budget_s: 30\n  stage1_budget_s: 60\n", 6, "rephotography", "over budget_s"),
    ("  max_iterations: 0\n", 7, "rephotography.max_iterations", "greater than or equal to 1"),
    ("  flow: dis\n", 7, "rephotography.flow", "unknown key"),
])
def test_a_bad_section_is_one_line_naming_file_line_and_field(tmp_path, lines, line, field, why):
    (tmp_path / "a.pt").write_bytes(b"")
    path = _mission(tmp_path, BASE + "rephotography:\n" + lines)
    with pytest.raises(MissionError) as e:
        load_mission(path)
    assert len(e.value.errors) == 1, e.value.errors
    assert e.value.errors[0].startswith(f"{path}:{line}: {field}: ") and why in e.value.errors[0]


def test_a_kadfp_checkpoint_is_found_beside_the_mission(tmp_path):
    (tmp_path / "w.pt").write_bytes(b"")
    m = load_mission(_mission(tmp_path, BASE + "rephotography: {method: kadfp, checkpoint: w.pt}\n"))
    assert patrol_config(m).rephoto.checkpoint == str(tmp_path / "w.pt")


@pytest.mark.parametrize("site", bench.SITES)
def test_the_bench_flies_the_patrols_configuration(tmp_path, site):
    patrol = patrol_config(load_mission(_mission(tmp_path, site=site))).rephoto
    rc, method = bench.mode_config("capture", site, bench.RephotoBenchConfig())
    assert method == "dis" and rc == replace(patrol, controller="6dof")  # the default mode: everything else equal
    full, _ = bench.mode_config("full", site, bench.QUICK)  # the quick run flies the same budgets
    assert full == replace(patrol, controller="interleaved", capture=replace(patrol.capture, enabled=False))


def test_config_show_says_each_value_and_its_source(tmp_path, monkeypatch):
    path = _mission(tmp_path, BASE + SECTION, site="yard")
    monkeypatch.setenv("REPHOTO_DATA", str(tmp_path / "from-env"))
    rows = {r.name: r for r in settings.effective(path, reports="R", patrol=PatrolConfig())}
    assert rows["rephotography.method"].value == "sift"
    assert rows["rephotography.method"].source == f"mission {path}:7"
    assert rows["rephotography.budget_s"].source == f"mission {path}:12"
    assert rows["safety.max_speed_m_s"].source == "default"
    assert rows["data"].source == "environment $REPHOTO_DATA" and rows["reports"].source == "flag --reports"
    assert rows["patrol.takeoff_alt_m"].value == PatrolConfig().takeoff_alt_m
    plain = {r.name: r for r in settings.effective(_mission(tmp_path, site="yard", name="b.yaml"))}
    assert plain["rephotography.theta_px"].value == 10.0 and "outdoor" in plain["rephotography.theta_px"].source


def test_rephoto_config_show_prints_the_flow_method_theta_and_every_budget(capsys):
    assert main(["config", "show", "--mission", "missions/demo-indoor.yaml", "--vehicle", "udpin:0.0.0.0:14550"]) == 0
    out = capsys.readouterr().out
    for name in ("method", "theta_px", "max_iterations", "budget_s", "stage1_iterations", "stage1_budget_s"):
        assert f"rephotography.{name} " in out
    assert "flag --vehicle" in out and "default (indoor site)" in out
    assert main(["config", "show", "--mission", "missions/demo-indoor.yaml", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["rephotography.theta_px"]["value"] == 5.0


def test_config_show_of_a_bad_mission_is_one_line_and_exit_2(tmp_path, capsys):
    path = _mission(tmp_path, BASE + "rephotography: {budget_s: -1}\n")
    assert main(["config", "show", "--mission", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}:6: rephotography.budget_s" in err[0]
