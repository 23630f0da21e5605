"""Training KADFP: ``train(preset_or_config, out_dir, ...) -> checkpoint path``.

CPU or CUDA, resumable (the checkpoint stores configs, step, optimizer and RNG state; each batch
is a pure function of (seed, step), so a resumed run continues exactly), a tqdm progress bar and
a JSONL loss log (``loss_log.jsonl``) beside ``checkpoint.pt``. The checkpoint's
``extra["train_scenes"]`` names the Strecha-style scenes trained on (this run's and those of the
``--init`` checkpoint it started from), so a benchmark can skip their sites (``scenes.trained_sites``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, default_collate
from tqdm import tqdm

from rephoto.errors import ConfigError, check_fields
from rephoto.stage2.kadfp.augment import PhotometricConfig
from rephoto.stage2.kadfp.checkpoint import load_model, read_checkpoint, save_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS, ModelConfig, config_from_dict
from rephoto.stage2.kadfp.data import (
    DataConfig,
    PhotoWarpDataset,
    PosedPair,
    PosedPairDataset,
    list_images,
    megadepth_pairs,
    strecha_pairs,
    to_tensors,
)
from rephoto.stage2.kadfp.losses import LossConfig, total_loss
from rephoto.stage2.kadfp.model import KADFP, count_parameters
from rephoto.stage2.kadfp.scenes import enclosing_scenes, log_hold_out, scenes_under
from rephoto.stage2.kadfp.sensor import SensorConfig
from rephoto.stage2.kadfp.simpairs import find_sim_pair_dirs, sim_posed_pairs
from rephoto.stage2.kadfp.warps import WarpConfig
from rephoto.stage2.keypoints import SiftConfig

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "loss_log.jsonl"


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    model: ModelConfig = field(default_factory=lambda: MODEL_PRESETS["small"])
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    steps: int = 20000
    batch_size: int = 4
    lr: float = 4e-4
    weight_decay: float = 1e-4
    warmup: int = 500
    min_lr_fraction: float = 0.05
    clip_grad: float = 1.0
    seed: int = 0
    ckpt_every: int = 500
    num_workers: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    amp: bool = True  # bf16 autocast, CUDA only

    def __post_init__(self) -> None:
        check_fields(self, {"steps": self.steps >= 0, "batch_size": self.batch_size >= 1, "lr": self.lr > 0,
                            "weight_decay": self.weight_decay >= 0, "warmup": self.warmup >= 0,
                            "min_lr_fraction": 0.0 <= self.min_lr_fraction <= 1.0, "clip_grad": self.clip_grad > 0,
                            "ckpt_every": self.ckpt_every >= 1, "num_workers": self.num_workers >= 0})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return config_from_dict(cls, d, "TrainConfig")


# Stage 2's residual motion after Stage 1: small rotations, scales and shifts.
_STAGE2_MOTION = WarpConfig(max_rotation=0.08, scale_range=(0.92, 1.08), max_aniso=0.04, max_shear=0.04,
                            max_shift=0.05, tps_jitter=0.03)


def _cpu_run(crop_hw: tuple[int, int], *, steps: int, loss: LossConfig | None = None,
             photometric: PhotometricConfig | None = None, lr: float = 4e-4, seed: int = 0,
             sensor: SensorConfig | None = None, hold_out: tuple[str, ...] = ()) -> TrainConfig:
    """A CPU run of the shipped model: batch 2 on Stage 2's motion, checkpoints every 50 steps."""
    data = DataConfig(crop_hw=crop_hw, max_keypoints=128, warp=_STAGE2_MOTION,
                      photometric=photometric or PhotometricConfig(), sift=SiftConfig(max_keypoints=256),
                      sensor=sensor, hold_out=hold_out)
    return TrainConfig(data=data, loss=loss or LossConfig(), steps=steps, batch_size=2, lr=lr, warmup=50,
                       ckpt_every=50, seed=seed, amp=False)


PRESETS: dict[str, TrainConfig] = {
    # The smoke test: CPU, 2 steps, 64×64 crops, a model of ~0.2 M parameters.
    "tiny": TrainConfig(
        model=MODEL_PRESETS["tiny"],
        data=DataConfig(
            crop_hw=(64, 64),
            max_keypoints=32,
            warp=WarpConfig(max_shift=0.05, scale_range=(0.9, 1.1), tps_grid=3),
            sift=SiftConfig(max_keypoints=64),
        ),
        steps=2,
        batch_size=1,
        warmup=1,
        ckpt_every=1,
        amp=False,
    ),
    # The model of the shipped weights at full training size; for a GPU (one CPU thread does ~23 s per step).
    "small": TrainConfig(),
    # The same model trained where no GPU is lent, in runs sized to a session on 2 cores. The
    # warps are the motion Stage 2 sees after Stage 1 (≤ ~10 px at the 320-px inference size), not
    # RAFT's large chairs-like motion. From scratch, photometric changes and the SED term together
    # kept a CPU run at zero flow's EPE for 300 steps, so ``cpu-warmup`` first learns plain warps
    # (no lighting change, no SED; ~1 s per step) and ``cpu`` goes on from it (``--init``) with
    # everything: lighting changes, posed pairs and SED (~1.5 s per step).
    "cpu-warmup": _cpu_run(
        (128, 160), steps=600, loss=LossConfig(w_sed=0.0), photometric=PhotometricConfig(p_apply=0.0)
    ),
    "cpu": _cpu_run((144, 192), steps=800),
    # Two more runs, each going on from the one before (``--init``) with the same data and a fresh
    # schedule: ``cpu-long`` (same seed as ``cpu``, so its first 800 batches repeat), then
    # ``cpu-extra`` at half the peak learning rate on new batches (seed 1).
    "cpu-long": _cpu_run((144, 192), steps=3000),
    "cpu-extra": _cpu_run((144, 192), steps=1000, lr=2e-4, seed=1),
    # A fifth run, from ``cpu-extra`` on new batches (seed 2), longer than a session: it resumes
    # from its checkpoint each time. The shipped weights are its export (weights/TRAINING.md).
    "cpu-more": _cpu_run((144, 192), steps=4000, lr=2e-4, seed=2),
    # Real training data: fine-tunes the shipped weights (``--init weights/kadfp.pt``) on new batches
    # (seed 3) at a quarter of ``cpu``'s peak rate, with the camera model (sensor.py: low light,
    # lamps, white balance, vignetting, noise, tone curves, JPEG) in place of ``photometric``. Of
    # Strecha only Herz-Jesus-P25 trains (posed pairs with real geometry for SED, and its photos);
    # P8 (the same church), entry-P10 and fountain-P11 stay held out for the benchmark.
    "cpu-real": _cpu_run((144, 192), steps=1500, lr=1e-4, seed=3, sensor=SensorConfig(),
                         hold_out=("Herz-Jesus-P8", "entry-P10", "fountain-P11")),
    # ``cpu-real`` sized for a GPU (``gpu_job``, which sets steps from the measured rate, batch 8 and
    # the data workers): the shipped model on Stage 2's motion and the camera model, larger crops.
    "gpu-real": replace(_cpu_run((192, 256), steps=3000, lr=2e-4, seed=4, sensor=SensorConfig(),
                                 hold_out=("Herz-Jesus-P8", "entry-P10", "fountain-P11")),
                        batch_size=8, warmup=100, ckpt_every=500, amp=True),
    # Paper-like sizes (RAFT widths, 12 iterations); needs a GPU.
    "paper": TrainConfig(
        model=MODEL_PRESETS["paper"],
        data=DataConfig(crop_hw=(368, 496)),
        steps=100000,
        batch_size=8,
        lr=2.5e-4,
        warmup=1000,
        ckpt_every=2000,
        num_workers=8,
    ),
}


def resolve_config(preset_or_config: str | TrainConfig) -> TrainConfig:
    if isinstance(preset_or_config, TrainConfig):
        return preset_or_config
    try:
        return PRESETS[preset_or_config]
    except KeyError as e:
        raise ConfigError(f"unknown training preset {preset_or_config!r}; choose one of {sorted(PRESETS)}") from e


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up then cosine decay to ``min_lr_fraction`` of ``lr`` (a pure function of step)."""
    warm = min(1.0, (step + 1) / max(1, cfg.warmup))
    prog = min(1.0, step / max(1, cfg.steps))
    cos = cfg.min_lr_fraction + (1 - cfg.min_lr_fraction) * 0.5 * (1 + math.cos(math.pi * prog))
    return cfg.lr * warm * cos


class MixedDataset(Dataset):
    """Sample ``i`` (any i ≥ 0) of a shuffled, epoch-wise concatenation of datasets.

    Epoch e visits every item of every dataset once, in a permutation seeded by (seed, e); the
    item is asked for index ``local + len·e`` so its random warp differs from epoch to epoch.
    """

    def __init__(self, datasets: Sequence[Dataset], seed: int, train_scenes: Sequence[str] = ()) -> None:
        self.train_scenes = list(train_scenes)  # Strecha-style scenes among the data (build_datasets)
        self.datasets = [d for d in datasets if len(d)]  # type: ignore[arg-type]
        if not self.datasets:
            raise ConfigError("no training data: every source is empty")
        self.lens = [len(d) for d in self.datasets]  # type: ignore[arg-type]
        self.offsets = np.cumsum([0, *self.lens])
        self.total = int(self.offsets[-1])
        self.seed = seed

    def __len__(self) -> int:
        return self.total

    def __getitem__(self, i: int) -> dict[str, Any]:
        epoch, r = divmod(int(i), self.total)
        j = int(np.random.default_rng([self.seed, 4, epoch]).permutation(self.total)[r])
        k = int(np.searchsorted(self.offsets, j, side="right") - 1)
        local = j - int(self.offsets[k])
        return self.datasets[k][local + self.lens[k] * epoch]


def build_datasets(
    data_dirs: Sequence[str | Path], cfg: TrainConfig, posed_pairs: Sequence[PosedPair] = ()
) -> MixedDataset:
    """Photos under ``data_dirs`` (warps), plus posed pairs found there and those given.

    Recognised inside a folder: Strecha-style scenes (``images/`` + ``gt_cameras/``), MegaDepth
    ``scene_info/*.npz`` (image paths relative to that folder) and simulator pair folders
    (``simpairs.json``, see ``rephoto.sim.pairs.generate_sim_pairs``). Strecha-style scenes named
    in ``cfg.data.hold_out`` give neither pairs nor photos; the result's ``train_scenes`` are the
    sorted names of those that train (by posed pairs or photos).
    """
    hold = set(cfg.data.hold_out)
    photos = list_images(data_dirs) if data_dirs else []
    pairs = list(posed_pairs)
    used: set[str] = set()
    held: set[str] = set()
    for d in data_dirs:
        d = Path(d)
        for sim in find_sim_pair_dirs(d):  # simulator pairs: posed pairs only, not also photo warps
            pairs += sim_posed_pairs(sim)
            photos = [p for p in photos if not p.is_relative_to(sim)]
        for scene in scenes_under(d):
            if scene.name in hold:
                held.add(scene.name)
            else:
                used.add(scene.name)
                pairs += strecha_pairs(scene)
        for npz in sorted(d.glob("scene_info/*.npz")):
            pairs += megadepth_pairs(d, npz)
    owners = enclosing_scenes(photos)
    held |= {o for o in owners if o in hold}
    used |= {o for o in owners if o is not None and o not in hold}
    kept = [p for p, o in zip(photos, owners, strict=True) if o not in hold]
    log_hold_out(hold, held, len(photos) - len(kept))
    photos = kept
    sets: list[Dataset] = []
    if photos:
        sets.append(PhotoWarpDataset(photos, cfg.data, cfg.seed))
    if pairs:
        sets.append(PosedPairDataset(pairs, cfg.data, cfg.seed))
    if not sets:
        raise ConfigError(f"no training images in {[str(d) for d in data_dirs]}: pass photo folders with --data DIR")
    log.info("training data: %d photos, %d posed pairs; scenes %s", len(photos), len(pairs), sorted(used) or "none")
    return MixedDataset(sets, cfg.seed, train_scenes=sorted(used))


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("TrainConfig.device is 'cuda' but no CUDA device is available")
    return torch.device(name)


def _comparable(d: dict[str, Any]) -> dict[str, Any]:
    """A stored train_config as it compares on resume: round-tripped through TrainConfig, so a
    config stored before a field was added compares with that field's default (the old behaviour)."""
    if d:
        with contextlib.suppress(ConfigError):  # one this version cannot read compares as stored (so differs)
            d = TrainConfig.from_dict(d).to_dict()
    return {k: v for k, v in d.items() if k not in ("steps", "device", "num_workers")}


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines after ``step`` (written after the last checkpoint of an interrupted run)."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
    path.write_text("".join(ln + "\n" for ln in keep))


def train_step(
    model: KADFP, batch: dict[str, Any], cfg: TrainConfig, device: torch.device
) -> tuple[torch.Tensor, dict[str, float]]:
    """Forward both directions of the warp pairs (and of the posed pairs, if any) and the loss."""
    w, p = batch["warp"], batch["pose"]
    B = w["img1"].shape[0]
    idx = torch.nonzero(p["valid"] > 0).flatten()
    n_pose = len(idx)
    img1, img2 = w["img1"], w["img2"]
    if n_pose:
        img1 = torch.cat([img1, p["img1"][idx]])
        img2 = torch.cat([img2, p["img2"][idx]])
    amp = cfg.amp and device.type == "cuda"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
        out12, out21 = model.forward_both(img1, img2, all_preds=True)
    p12 = [f.float() for f in out12["flow_preds"]]
    p21 = [f.float() for f in out21["flow_preds"]]
    fw, bw = [f[:B] for f in p12], [f[:B] for f in p21]
    if n_pose:
        ab, ba = [f[B:] for f in p12], [f[B:] for f in p21]
        pose = {"F": p["F"][idx], "valid": p["valid"][idx]}
        return total_loss(fw, bw, w, ab, ba, pose, cfg.loss)
    return total_loss(fw, bw, w, None, None, None, cfg.loss)


def train(
    preset_or_config: str | TrainConfig,
    out_dir: str | Path,
    *,
    data_dirs: Sequence[str | Path] = (),
    posed_pairs: Sequence[PosedPair] = (),
    resume: bool = True,
    max_steps: int | None = None,
    progress: bool = True,
    init: str | Path | None = None,
    stop: Callable[[int], bool] | None = None,
) -> Path:
    """Train (or resume training) KADFP; returns the path of the latest checkpoint.

    ``max_steps`` stops early at that global step (the LR schedule still follows ``cfg.steps``).
    ``init``: start a new run from that checkpoint's weights (same model config; a fresh optimizer
    and step 0); ignored when resuming. ``stop(step)`` is asked after every step; when it says
    True the run checkpoints there and returns (a wall-time budget, say), resumable like any stop.
    """
    cfg = resolve_config(preset_or_config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = out / CHECKPOINT_NAME, out / LOG_NAME
    device = _device(cfg.device)
    end = cfg.steps if max_steps is None else min(cfg.steps, max_steps)

    torch.manual_seed(cfg.seed)
    model = KADFP(cfg.model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, eps=1e-8)
    # Strecha-style scenes trained on, by this run and the runs it started from
    step, scenes = _start_from(cfg, model, opt, ckpt_path, log_path, resume=resume, init=init)
    (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    log.info("KADFP %s encoder, %d parameters, on %s", cfg.model.encoder.value, count_parameters(model), device)
    if step >= end:
        if not ckpt_path.is_file():
            save_checkpoint(ckpt_path, model, cfg.model, step=step, optimizer=opt, train_config=cfg.to_dict())
        return ckpt_path

    data = build_datasets(data_dirs, cfg, posed_pairs)
    scenes |= set(data.train_scenes)
    loader = DataLoader(
        data,
        batch_size=cfg.batch_size,
        sampler=range(step * cfg.batch_size, end * cfg.batch_size),  # type: ignore[arg-type]
        num_workers=cfg.num_workers,
        collate_fn=default_collate,
        pin_memory=device.type == "cuda",
    )

    def save(at: int) -> None:
        extra = {"torch_rng": torch.get_rng_state(), "init": str(init) if init is not None else None,
                 "train_scenes": sorted(scenes)}
        save_checkpoint(ckpt_path, model, cfg.model, step=at, optimizer=opt, train_config=cfg.to_dict(), extra=extra)

    _run_steps(model, opt, loader, cfg, device, step=step, end=end, log_path=log_path, progress=progress,
               stop=stop, save=save)
    return ckpt_path


def _start_from(cfg: TrainConfig, model: KADFP, opt: torch.optim.Optimizer, ckpt_path: Path, log_path: Path, *,
                resume: bool, init: str | Path | None) -> tuple[int, set[str]]:
    """Where a run starts: (step, scenes trained on so far). Resuming loads the checkpoint's weights,
    optimizer and RNG state (refused if it was trained with another config) and cuts the loss log
    back to its step; a new run removes the old log, and with ``init`` starts from those weights."""
    step = 0
    scenes: set[str] = set()
    if resume and ckpt_path.is_file():
        blob = read_checkpoint(ckpt_path)
        if _comparable(blob.get("train_config") or {}) != _comparable(cfg.to_dict()):
            raise ConfigError(f"{ckpt_path} was trained with a different config; use another --out or resume=False")
        model.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optimizer"])
        step = int(blob["step"])
        scenes |= set(blob["extra"].get("train_scenes", []))
        if "torch_rng" in blob["extra"]:
            torch.set_rng_state(blob["extra"]["torch_rng"])
        _truncate_log(log_path, step)
        log.info("resuming %s at step %d", ckpt_path, step)
    else:
        if log_path.exists():
            log_path.unlink()
        if init is not None:
            start, start_blob = load_model(init, cfg.model)
            model.load_state_dict(start.state_dict())
            scenes |= set((start_blob.get("extra") or {}).get("train_scenes", []))
            log.info("starting from the weights of %s", init)
    return step, scenes


def _run_steps(model: KADFP, opt: torch.optim.Optimizer, loader: DataLoader, cfg: TrainConfig,
               device: torch.device, *, step: int, end: int, log_path: Path, progress: bool,
               stop: Callable[[int], bool] | None, save: Callable[[int], None]) -> None:
    """The training steps from ``step`` to ``end``: one per batch, each logged to ``log_path``; checkpointed
    (``save``) every ``cfg.ckpt_every`` steps, at the end, and where ``stop`` says so."""
    model.train()
    bar = tqdm(total=end, initial=step, disable=not progress, desc="train kadfp", unit="step")
    with log_path.open("a") as flog:
        for batch in loader:
            t0 = time.perf_counter()
            lr = lr_at(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            loss, parts = train_step(model, to_tensors(batch, device), cfg, device)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite training loss at step {step}: {parts}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad)
            opt.step()
            step += 1
            rec = {"step": step, "lr": lr, **parts, "seconds": round(time.perf_counter() - t0, 4)}
            flog.write(json.dumps(rec) + "\n")
            flog.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{parts['total']:.3f}")
            stopping = stop is not None and stop(step)
            if step % cfg.ckpt_every == 0 or step == end or stopping:
                save(step)
            if stopping:
                log.info("stopped at step %d on request", step)
                break
    bar.close()
