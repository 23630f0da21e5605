"""KADFP's runtimes (issue 27): the ONNX export matches its checkpoint, is cached and checked, and each bad
input (an export of another checkpoint, a runtime not installed, a pair too small) is one line, exit 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rephoto.cli import main
from rephoto.errors import CheckpointError, ConfigError, InputFileError
from rephoto.stage2.kadfp import runtime
from rephoto.stage2.kadfp.checkpoint import save_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS
from rephoto.stage2.kadfp.model import KADFP
from rephoto.stage2.keyflow import nearest_within
from rephoto.stage2.methods import KADFPInferenceConfig, KADFPMethod

TINY = MODEL_PRESETS["tiny"]
onnx_only = pytest.mark.skipif(not (runtime.runtime_installed("onnxruntime") and runtime.runtime_installed("onnx")),
                               reason="onnxruntime and onnx not installed")


def _ckpt(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    return save_checkpoint(path, KADFP(TINY), TINY, step=seed)


def _pair(h: int = 44, w: int = 60) -> tuple[np.ndarray, np.ndarray]:
    a, b = runtime.test_pair((h, w), seed=3)
    return a, b


@onnx_only
def test_onnx_export_matches_torch_at_an_odd_size_and_is_reused(tmp_path: Path) -> None:
    ckpt = _ckpt(tmp_path / "a.pt", 1)
    a, b = _pair()  # 44×60: not a multiple of the stride, padded inside
    torch.manual_seed(1)
    want = runtime.TorchNet(KADFP(TINY), iters=2, threads=1)(a, b)
    net = runtime.OnnxNet(ckpt, iters=2, threads=1, export_dir=tmp_path / "cache")
    got = net(a, b)
    assert got[0].shape == (44, 60, 2) and got[1].shape == (44, 60, 2)
    assert max(float(np.abs(g - w).max()) for g, w in zip(got, want, strict=True)) < 1e-3
    assert np.abs(got[0]).max() > 0  # a flow, not zeros
    export = net.path_for((48, 64))
    record = json.loads(export.with_suffix(".json").read_text())
    assert record["checkpoint_sha256"] == runtime.file_sha256(ckpt) and record["iters"] == 2
    mtime = export.stat().st_mtime_ns
    again = runtime.OnnxNet(ckpt, iters=2, threads=1, export_dir=tmp_path / "cache")(a, b)
    assert export.stat().st_mtime_ns == mtime  # loaded from the cache, not exported again
    np.testing.assert_allclose(again[0], got[0], atol=1e-5)


class _Counting:
    """An ONNX session (or any callable holder of ``run``) that counts its runs."""

    def __init__(self, inner) -> None:
        self.inner, self.runs = inner, 0

    def run(self, *args):
        self.runs += 1
        return self.inner.run(*args)


@onnx_only
def test_the_first_images_encodings_are_reused_while_it_comes_back(tmp_path: Path) -> None:
    """Stage 2 aligns one target against every look: each look encodes only the current view, and the flows
    are those of a network that encodes both."""
    ckpt = _ckpt(tmp_path / "a.pt", 1)
    a, b = _pair(48, 64)
    c = np.ascontiguousarray(np.roll(b, 2, axis=1))
    net = runtime.OnnxNet(ckpt, iters=2, threads=1, export_dir=tmp_path / "cache")
    encoder, refine = net.sessions((48, 64))
    counting = _Counting(encoder)
    net._sessions[(48, 64)] = (counting, refine)
    first, second = net(a, b), net(a, c)
    assert counting.runs == 3  # a once, b, c
    fresh = runtime.OnnxNet(ckpt, iters=2, threads=1, export_dir=tmp_path / "cache")
    for got, want in ((first, fresh(a, b)), (second, fresh(a, c))):
        np.testing.assert_allclose(got[0], want[0], atol=1e-6)
        np.testing.assert_allclose(got[1], want[1], atol=1e-6)
    net(c, a)  # another first image: encoded
    assert counting.runs == 5
    torch.manual_seed(0)
    tnet = runtime.TorchNet(KADFP(TINY), iters=2, threads=1)
    calls = []
    encode = tnet.model.encode
    tnet.model.encode = lambda x: calls.append(x.shape) or encode(x)
    t1, t2 = tnet(a, b), tnet(a, c)
    assert len(calls) == 3
    with torch.inference_mode():
        x1, x2 = (torch.from_numpy(x) for x in runtime.to_input(a, c))
        fw, bw = tnet.model.forward_both(x1, x2, iters=2, all_preds=False)
    np.testing.assert_allclose(t2[0], runtime.from_output(fw["flow"].numpy(), bw["flow"].numpy(), (48, 64))[0],
                               atol=1e-5)
    assert np.abs(t1[0] - t2[0]).max() > 0  # a new current view, a new flow


@onnx_only
def test_an_export_of_another_checkpoint_is_refused_in_one_line(tmp_path: Path, capsys, monkeypatch) -> None:
    first, second = _ckpt(tmp_path / "first.pt", 1), _ckpt(tmp_path / "second.pt", 2)
    monkeypatch.setenv("REPHOTO_CACHE_DIR", str(tmp_path))
    cache = runtime.cache_dir()  # where the CLI below looks too
    a, b = _pair(64, 64)
    one = runtime.OnnxNet(first, iters=2, threads=1, export_dir=cache)
    one(a, b)
    two = runtime.OnnxNet(second, iters=2, threads=1, export_dir=cache)
    for suffix in (".onnx", ".json"):  # the first checkpoint's export, where the second's belongs
        shutil.copy(one.path_for((64, 64)).with_suffix(suffix), two.path_for((64, 64)).with_suffix(suffix))
    with pytest.raises(CheckpointError, match=r"does not match checkpoint .*second\.pt .*checkpoint_sha256"):
        two(a, b)
    for name, img in (("t.png", a), ("c.png", b)):
        cv2.imwrite(str(tmp_path / name), img)
    code = main(["align", str(tmp_path / "t.png"), str(tmp_path / "c.png"), "--checkpoint", str(second),
                 "--runtime", "onnxruntime", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "does not match checkpoint" in err and "Traceback" not in err


def test_a_runtime_not_installed_is_one_line(tmp_path: Path, photo: np.ndarray, monkeypatch, capsys) -> None:
    real = runtime.importlib.util.find_spec
    monkeypatch.setattr(runtime.importlib.util, "find_spec", lambda n, *a: None if n == "onnxruntime" else real(n))
    with pytest.raises(ConfigError, match="onnxruntime is not installed"):
        runtime.resolve_runtime("onnxruntime")
    assert runtime.resolve_runtime("auto") == "torch"  # auto falls back to torch
    cv2.imwrite(str(tmp_path / "t.png"), photo)
    code = main(["align", str(tmp_path / "t.png"), str(tmp_path / "t.png"), "--checkpoint",
                 str(_ckpt(tmp_path / "a.pt", 1)), "--runtime", "onnxruntime", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "onnxruntime is not installed" in err


@pytest.mark.parametrize("hw", [(12, 40), (200, 10)])
def test_a_pair_too_small_for_the_stride_is_one_line(tmp_path: Path, hw, capsys) -> None:
    a, b = _pair(*hw)
    m = KADFPMethod(KADFP(TINY), KADFPInferenceConfig(runtime="torch"))
    with pytest.raises(InputFileError, match="too small for its stride of 8"):
        m.flow_pair(a, b)
    for name, img in (("t.png", a), ("c.png", b)):
        cv2.imwrite(str(tmp_path / name), img)
    code = main(["align", str(tmp_path / "t.png"), str(tmp_path / "c.png"), "--checkpoint",
                 str(_ckpt(tmp_path / "a.pt", 1)), "--runtime", "torch", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "too small" in err and "Traceback" not in err
    KADFPMethod(KADFP(TINY), KADFPInferenceConfig(runtime="torch")).flow_pair(*_pair(16, 16))  # the least it takes


def test_threads_follow_the_cpus_this_process_may_use(monkeypatch) -> None:
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5}, raising=False)
    assert runtime.available_cpus() == 6 and runtime.default_threads() == 3
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {3}, raising=False)
    assert runtime.default_threads() == 1
    assert runtime.TorchNet(KADFP(TINY), iters=1).threads == 1


def test_nearest_within_is_the_brute_force_nearest_inside_the_bound() -> None:
    rng = np.random.default_rng(7)
    pts = np.round(rng.random((400, 2)) * 100, 1)  # rounded: ties and shared cells occur
    q = np.concatenate([rng.random((300, 2)) * 100, pts[:20] + 0.3, [[np.nan, 5.0], [-50.0, 1e9]]])
    d2 = np.linalg.norm(q[:, None] - pts[None], axis=2)
    for bound in (0.5, 2.0, 7.5):
        dist, idx = nearest_within(pts, q, bound)
        want = np.nanmin(np.where(np.isnan(d2), np.inf, d2), axis=1)
        inside = want <= bound
        assert inside.sum() > 10 and (~inside).sum() >= 2
        np.testing.assert_allclose(dist[inside], want[inside], atol=1e-9)
        np.testing.assert_allclose(d2[np.flatnonzero(inside), idx[inside]], want[inside], atol=1e-9)
        assert np.isinf(dist[~inside]).all()
    assert np.isinf(nearest_within(pts, q, -1.0)[0]).all()


@onnx_only
def test_with_an_export_cached_kadfp_runs_without_importing_torch(tmp_path: Path) -> None:
    ckpt = _ckpt(tmp_path / "a.pt", 1)
    runtime.OnnxNet(ckpt, iters=2, threads=1, export_dir=tmp_path / "cache")(*_pair(48, 64))
    code = textwrap.dedent(f"""\
        import sys
        from rephoto.stage2.kadfp.runtime import test_pair
        from rephoto.stage2.methods import KADFPInferenceConfig, make_method
        m = make_method("kadfp", {str(ckpt)!r}, KADFPInferenceConfig(runtime="onnxruntime", iters=2,
                        export_dir={str(tmp_path / "cache")!r}, fuse=None))
        fw, bw = m.flow_pair(*test_pair((48, 64), seed=3))
        print(fw.shape, "torch" in sys.modules)""")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(48, 64, 2) False"


def test_auto_takes_onnxruntime_only_where_an_export_can_be_made_or_torch_is_absent(monkeypatch) -> None:
    real = runtime.importlib.util.find_spec
    if real("onnxruntime") is None:
        pytest.skip("onnxruntime not installed")
    missing: set[str] = set()
    monkeypatch.setattr(runtime.importlib.util, "find_spec", lambda n, *a: None if n in missing else real(n))
    missing.add("onnx")  # torch but no exporter: torch runs it
    assert runtime.resolve_runtime("auto") == "torch"
    missing.add("torch")  # neither: only a cached export can run, under onnxruntime
    assert runtime.resolve_runtime("auto") == "onnxruntime"
    with pytest.raises(ConfigError, match="making one needs torch"):
        runtime.export_onnx("none.pt", "none.onnx", (32, 32), 1)
