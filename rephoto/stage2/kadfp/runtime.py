"""Where KADFP's network runs: the torch model, or its ONNX export under ONNX Runtime.

Both take two same-size uint8 RGB images h×w×3 and return both flows (h×w×2 float32 each, the
network's ``forward_both`` at ``iters`` GRU iterations), padding to the network's stride inside. The
first image's encodings are kept for the next calls (``EncodingCache``): Stage 2 aligns one target
photo against every look, so each look encodes only the current view.

The ONNX export is made from the torch checkpoint at first use, one per padded input size (the
Twins encoder's windows fix the graph's shapes when traced), as two graphs: the encoder of one image,
and the correlation and update loop from two images' encodings. It goes into a cache keyed by the checkpoint's
SHA-256: ``$REPHOTO_CACHE_DIR`` or ``$XDG_CACHE_HOME/rephoto`` (default ``~/.cache/rephoto``), under
``kadfp-onnx/``. Each export is checked against the torch model on a seeded test pair before it is
kept, and records what it was made from in a JSON beside it; a file whose record does not match the
checkpoint is refused (CheckpointError). With an export in the cache, a process that runs KADFP never
imports torch: ``rephoto align`` on one pair starts in about a second.

Threads: ``default_threads()``, half the CPUs this process may run on (at least one), since DIS and
SIFT run beside the network on the other half (``stage2.methods``, ``stage2.align``).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import platform
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import CheckpointError, ConfigError, InputFileError

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "onnxruntime")
STRIDE = 8  # the network's output stride: inputs are padded to a multiple of it
MIN_SIDE = 2 * STRIDE  # the smallest image side (px, at the network's work size) it can flow
EXPORT_FORMAT = "rephoto-kadfp-onnx-3"  # 2: an encoder graph and a refinement graph; 3: exp / sum softmax
OPSET = 17
# Largest flow difference (px) allowed between an export and its torch checkpoint on the test pair;
# the two agree to ~1e-4 px in float32.
EXPORT_TOLERANCE_PX = 0.01


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """The network's intra-op threads: half the available CPUs, at least one (DIS and SIFT take the rest)."""
    return max(1, available_cpus() // 2)


def runtime_installed(name: str) -> bool:
    module = {"torch": "torch", "onnxruntime": "onnxruntime", "onnx": "onnx"}.get(name)
    return module is not None and importlib.util.find_spec(module) is not None


def resolve_runtime(name: str, device: str = "cpu") -> str:
    """``auto``: ONNX Runtime on the CPU where it is installed and can be given an export (torch and onnx make
    one; without torch only a cached export runs), else torch. A named runtime that is not installed is a
    ConfigError (one line)."""
    if name not in RUNTIMES:
        raise ConfigError(f"KADFP runtime {name!r}: choose one of {', '.join(RUNTIMES)}")
    if name == "auto":
        exportable = runtime_installed("onnx") or not runtime_installed("torch")
        return "onnxruntime" if device == "cpu" and runtime_installed("onnxruntime") and exportable else "torch"
    if not runtime_installed(name):
        raise ConfigError(f"KADFP runtime {name} is not installed (pip install {name}); or run with --runtime torch")
    if name == "onnxruntime" and device != "cpu":
        raise ConfigError(f"KADFP runtime onnxruntime runs on the CPU here, not on {device!r}; use --runtime torch")
    return name


def check_size(hw: tuple[int, int]) -> None:
    """InputFileError (one line) for an image too small for the network's stride."""
    if min(hw) < MIN_SIDE:
        raise InputFileError(f"KADFP: the pair is {hw[1]}×{hw[0]} px at the network's work size, too small for its "
                             f"stride of {STRIDE} (each side needs >= {MIN_SIDE} px); use --method dis")


def padded_size(hw: tuple[int, int]) -> tuple[int, int]:
    return -(-hw[0] // STRIDE) * STRIDE, -(-hw[1] // STRIDE) * STRIDE


def to_input(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two uint8 h×w×3 images as 1×3×H×W float32 in [0, 1], padded (edge, right/bottom) to the stride."""
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"KADFP: need two same-size h×w×3 images, got {a.shape}, {b.shape}")
    check_size(a.shape[:2])
    H, W = padded_size(a.shape[:2])
    pad = ((0, H - a.shape[0]), (0, W - a.shape[1]), (0, 0))
    out = []
    for img in (a, b):
        x = np.pad(img, pad, mode="edge") if any(p[1] for p in pad) else img
        out.append(np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32) * np.float32(1 / 255))
    return out[0], out[1]


def from_output(fw: np.ndarray, bw: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """1×2×H×W flows cropped to h×w and as h×w×2 float32."""
    h, w = hw
    return (np.ascontiguousarray(fw[0, :, :h, :w].transpose(1, 2, 0), np.float32),
            np.ascontiguousarray(bw[0, :, :h, :w].transpose(1, 2, 0), np.float32))


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_dir() -> Path:
    root = os.environ.get("REPHOTO_CACHE_DIR")
    if root:
        return Path(root) / "kadfp-onnx"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "rephoto" / "kadfp-onnx"


def test_pair(hw: tuple[int, int], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A seeded textured uint8 pair h×w×3, the second shifted by a few px: what an export is checked on."""
    rng = np.random.default_rng(seed)
    h, w = hw
    base = rng.random((h + 8, w + 8, 3))
    k = np.ones(3) / 3
    for axis in (0, 1):  # a little smoothing, so the flow is defined
        base = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), axis, base)
    img = (255 * (base - base.min()) / (np.ptp(base) + 1e-9)).astype(np.uint8)
    return np.ascontiguousarray(img[:h, :w]), np.ascontiguousarray(img[3 : 3 + h, 2 : 2 + w])


class EncodingCache:
    """The network's encodings of the last ``size`` first images, by content (a uint8 image's bytes and
    shape): a target aligned against every look is encoded once. Capture on alignment alternates the
    target and its reduced copy, hence two; 0 keeps none."""

    def __init__(self, size: int = 2) -> None:
        self.size = max(0, size)
        self._entries: list[tuple[tuple, Any]] = []  # most recent last
        self._lock = threading.Lock()

    def get(self, img: np.ndarray, encode: Callable[[], Any]) -> Any:
        img = np.ascontiguousarray(img)
        key = (img.shape, img.dtype.str, hashlib.blake2b(img.data, digest_size=16).digest())
        with self._lock:
            for i, (k, value) in enumerate(self._entries):
                if k == key:
                    self._entries.append(self._entries.pop(i))
                    return value
        value = encode()
        with self._lock:
            self._entries = [*self._entries, (key, value)][-self.size:] if self.size else []
        return value


# ---- torch -----------------------------------------------------------------------------------------


class TorchNet:
    """The torch model (``rephoto.stage2.kadfp.model.KADFP``) on ``device`` with ``threads`` intra-op threads."""

    runtime = "torch"

    def __init__(self, model: Any, iters: int | None, device: str = "cpu", threads: int | None = None) -> None:
        import torch

        self.model, self.iters = model.eval(), iters
        self.device = torch.device(device)
        self.model.to(self.device)
        self.threads = threads or default_threads()
        self.encodings = EncodingCache()

    def __call__(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        x1, x2 = (torch.from_numpy(x).to(self.device) for x in to_input(a, b))
        prev = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                f1, c1 = self.encodings.get(a, lambda: self.model.encode(x1))
                f2, c2 = self.model.encode(x2)
                fw, bw = self.model.refine_both(f1, f2, c1, c2, iters=self.iters, all_preds=False)
        finally:
            torch.set_num_threads(prev)
        return from_output(fw["flow"].cpu().numpy(), bw["flow"].cpu().numpy(), a.shape[:2])


# ---- ONNX Runtime ----------------------------------------------------------------------------------


def encoder_path(path: Path) -> Path:
    """The encoder graph beside an export's refinement graph ``path``."""
    return path.with_name(f"{path.stem}.encoder.onnx")


def export_onnx(checkpoint: str | Path, dst: str | Path, hw: tuple[int, int], iters: int | None) -> dict[str, Any]:
    """Export the checkpoint at padded size ``hw`` and ``iters`` as two graphs, the encoder of one image
    (``encoder_path(dst)``) and ``refine_both`` (``dst``, + ``.json``), checked together against the torch
    ``forward_both`` on ``test_pair``; CheckpointError (nothing kept) if they differ."""
    for needed in ("torch", "onnx"):
        if not runtime_installed(needed):
            raise ConfigError(f"no KADFP export is cached for this checkpoint and size, and making one needs "
                              f"{needed} (pip install {needed}); or run with --runtime torch")
    import torch

    from rephoto.stage2.kadfp.checkpoint import load_model

    model, blob = load_model(checkpoint)
    n_iters = int(model.cfg.iters if iters is None else iters)

    class Encode(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self.net.encode(x)

    class Refine(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, f1: torch.Tensor, f2: torch.Tensor, c1: torch.Tensor,
                    c2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            fw, bw = self.net.refine_both(f1, f2, c1, c2, iters=n_iters, all_preds=False)
            return fw["flow"], bw["flow"]

    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}.{threading.get_ident()}.tmp"
    tmp, tmp_enc = dst.with_name(f"{dst.name}.{tag}"), dst.with_name(f"{encoder_path(dst).name}.{tag}")
    a, b = test_pair(hw)
    x1, x2 = (torch.from_numpy(x) for x in to_input(a, b))
    prev = torch.get_num_threads()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on Python-int shapes: the size is fixed here
            (f1, c1), (f2, c2) = model.eval().encode(x1), model.encode(x2)
            torch.onnx.export(Encode().eval(), (x1,), str(tmp_enc), dynamo=False, opset_version=OPSET,
                              input_names=["image"], output_names=["fmap", "ctx"])
            torch.onnx.export(Refine().eval(), (f1, f2, c1, c2), str(tmp), dynamo=False, opset_version=OPSET,
                              input_names=["fmap1", "fmap2", "ctx1", "ctx2"], output_names=["flow_fw", "flow_bw"])
        torch.set_num_threads(default_threads())
        with torch.inference_mode():
            want = [f["flow"].numpy() for f in model.forward_both(x1, x2, iters=n_iters, all_preds=False)]
        enc = _session(tmp_enc, default_threads())
        got = _flows(_session(tmp, default_threads()), enc.run(None, {"image": x1.numpy()}),
                     enc.run(None, {"image": x2.numpy()}))
        diff = max(float(np.abs(g - w).max()) for g, w in zip(got, want, strict=True))
        if not diff <= EXPORT_TOLERANCE_PX:
            raise CheckpointError(f"KADFP export of {checkpoint} does not match its checkpoint: flows differ by "
                                  f"{diff:.3g} px (tolerance {EXPORT_TOLERANCE_PX} px); run with --runtime torch")
        record = {"format": EXPORT_FORMAT, "checkpoint_sha256": file_sha256(checkpoint), "size": list(hw),
                  "iters": n_iters, "requested_iters": iters, "encoder": model.cfg.encoder.value,
                  "step": int(blob.get("step", -1)), "max_diff_px": diff, "opset": OPSET,
                  "torch": torch.__version__, "graphs": {"encoder": encoder_path(dst).name, "refine": dst.name}}
        os.replace(tmp_enc, encoder_path(dst))
        dst.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
        os.replace(tmp, dst)  # last: the refinement graph's presence marks a whole export
    finally:
        torch.set_num_threads(prev)
        tmp.unlink(missing_ok=True)
        tmp_enc.unlink(missing_ok=True)
    log.info("exported KADFP %s at %d×%d, %d iterations, to %s (max diff %.2g px)", checkpoint, hw[1], hw[0],
             n_iters, dst, diff)
    return record


def _flows(refine: Any, encoded1: list[np.ndarray], encoded2: list[np.ndarray]) -> list[np.ndarray]:
    """Both flows from the refinement graph's session and the two images' encodings (fmap, ctx)."""
    return refine.run(None, {"fmap1": encoded1[0], "fmap2": encoded2[0], "ctx1": encoded1[1], "ctx2": encoded2[1]})


def _session(path: Path, threads: int, *, optimized: bool = False, save: Path | None = None) -> Any:
    """An ONNX Runtime CPU session; ``optimized``: ``path`` is already optimized (no graph passes at load);
    ``save``: write the optimized graph there."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    L = ort.GraphOptimizationLevel
    so.graph_optimization_level = L.ORT_DISABLE_ALL if optimized else L.ORT_ENABLE_ALL
    if save is not None:
        so.optimized_model_filepath = str(save)
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _optimized_path(path: Path) -> Path:
    """Where ONNX Runtime's optimized graph of an export is kept: it may hold this CPU's own layouts, so
    it is named by the runtime's version and the machine (the portable export stays beside it)."""
    import onnxruntime as ort

    tag = hashlib.sha256(f"{ort.__version__}|{platform.node()}|{platform.machine()}|{platform.processor()}"
                         .encode()).hexdigest()[:12]
    return path.with_name(f"{path.stem}.opt-{tag}.onnx")


class OnnxNet:
    """The checkpoint's network under ONNX Runtime: two sessions (encoder, refinement) per padded input
    size, exported on first use (``export_onnx``) into ``export_dir`` (default ``cache_dir()``); the first
    image's encodings are reused while it comes back (``EncodingCache``)."""

    runtime = "onnxruntime"

    def __init__(self, checkpoint: str | Path, iters: int | None, threads: int | None = None,
                 export_dir: str | Path | None = None, expect_encoder: Any = None) -> None:
        from rephoto.stage2.kadfp.checkpoint import read_checkpoint

        p = Path(checkpoint)
        if not p.is_file():
            read_checkpoint(p)  # its one-line CheckpointError, naming the training command
        self.checkpoint, self.iters = p, iters
        self.sha256 = file_sha256(p)
        self.threads = threads or default_threads()
        self.export_dir = Path(export_dir) if export_dir is not None else cache_dir()
        self.expect_encoder = None if expect_encoder is None else str(getattr(expect_encoder, "value", expect_encoder))
        self._sessions: dict[tuple[int, int], tuple[Any, Any]] = {}
        self._lock = threading.Lock()
        self.encodings = EncodingCache()

    def path_for(self, hw: tuple[int, int]) -> Path:
        """The export's refinement graph (its record beside it as ``.json``, its encoder ``encoder_path``)."""
        it = "cfg" if self.iters is None else str(self.iters)
        fmt = EXPORT_FORMAT.rsplit("-", 1)[1]  # a cache of another format is not read
        return self.export_dir / f"kadfp-{self.sha256[:16]}-{hw[0]}x{hw[1]}-it{it}-f{fmt}.onnx"

    def _check_record(self, path: Path, hw: tuple[int, int]) -> None:
        try:
            rec = json.loads(path.with_suffix(".json").read_text())
        except (OSError, ValueError) as e:
            raise CheckpointError(f"exported KADFP model {path} has no readable record ({type(e).__name__}); "
                                  "delete it to export again") from None
        want = {"format": EXPORT_FORMAT, "checkpoint_sha256": self.sha256, "size": list(hw),
                "requested_iters": self.iters}
        bad = [k for k, v in want.items() if rec.get(k) != v]
        if bad:
            raise CheckpointError(f"exported KADFP model {path} does not match checkpoint {self.checkpoint} "
                                  f"({', '.join(bad)} differ); delete it to export again")
        if self.expect_encoder is not None and rec.get("encoder") != self.expect_encoder:
            raise CheckpointError(f"KADFP checkpoint {self.checkpoint} has a {rec.get('encoder')} feature encoder, "
                                  f"expected {self.expect_encoder}")

    def sessions(self, hw: tuple[int, int]) -> tuple[Any, Any]:
        """(encoder, refinement) sessions at padded size ``hw``, exported first if need be."""
        with self._lock:
            pair = self._sessions.get(hw)
            if pair is None:
                path = self.path_for(hw)
                if not path.is_file():
                    export_onnx(self.checkpoint, path, hw, self.iters)
                self._check_record(path, hw)
                pair = self._sessions[hw] = (self._load(encoder_path(path)), self._load(path))
            return pair

    def _load(self, path: Path) -> Any:
        try:
            opt = _optimized_path(path)
            if opt.is_file():  # the graph passes are done: loads in ~0.03 s instead of ~0.3 s
                return _session(opt, self.threads, optimized=True)
            tmp = opt.with_name(f"{opt.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            s = _session(path, self.threads, save=tmp)
            os.replace(tmp, opt)
            return s
        except Exception as e:  # ONNX Runtime raises its own, unexported classes
            raise CheckpointError(f"exported KADFP model {path} cannot be loaded ({type(e).__name__}); "
                                  "delete it to export again") from None

    def __call__(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x1, x2 = to_input(a, b)
        encoder, refine = self.sessions(tuple(x1.shape[-2:]))
        encoded1 = self.encodings.get(a, lambda: encoder.run(None, {"image": x1}))
        fw, bw = _flows(refine, encoded1, encoder.run(None, {"image": x2}))
        return from_output(fw, bw, a.shape[:2])
