"""``rephoto align`` (dense flow, key flow and E_kpa of a pair, or of every pair of a CSV) and ``rephoto train``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rephoto.cli._common import add, parse_floats
from rephoto.errors import ConfigError


def cmd_align(args: argparse.Namespace) -> int:
    from rephoto.stage2 import align
    from rephoto.stage2.keyflow import KeyFlowConfig

    positional = [a for a in (args.target, args.current) if a is not None]
    if len(positional) != (0 if args.pairs is not None else 2):
        raise ConfigError("align: give TARGET and CURRENT, or --pairs FILE.csv")
    if args.pairs is not None:
        return _align_batch(args)
    Ks = []  # 3×3 K per photo from 'fx,fy,cx,cy' (its own pixels, centres at integers), or None
    for who, text in (("target", args.target_intrinsics), ("current", args.current_intrinsics)):
        fx, fy, cx, cy = parse_floats(text, 4, f"--{who}-intrinsics") if text is not None else (1, 1, 0, 0)
        if fx <= 0 or fy <= 0:
            raise ConfigError(f"--{who}-intrinsics: focal lengths must be > 0, got {text!r}")
        Ks.append(None if text is None else [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if (Ks[0] is None) != (Ks[1] is None):
        raise ConfigError("--target-intrinsics and --current-intrinsics: give both or neither")
    result = align.align_files(
        Path(args.target), Path(args.current), Path(args.out), method=args.method,
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        cfg=KeyFlowConfig() if args.no_refine else None,
        kadfp=_kadfp_config(args), K_target=Ks[0], K_current=Ks[1],
    )
    if not result.aligned:
        print(f"not aligned ({args.method}): {result.reason}; wrote {args.out}", file=sys.stderr)
        return 3
    print(f"E_kpa {result.e_kpa:.2f} px over {result.n_keyflow} key flows ({args.method}); wrote {args.out}")
    return 0


def _kadfp_config(args: argparse.Namespace) -> Any:
    from rephoto.stage2.methods import KADFPInferenceConfig

    return KADFPInferenceConfig(runtime=args.runtime, **({"fuse": None} if args.no_fuse else {}))


def _align_batch(args: argparse.Namespace) -> int:
    from rephoto.stage2.batch import align_pairs
    from rephoto.stage2.keyflow import KeyFlowConfig

    if args.target_intrinsics or args.current_intrinsics:
        raise ConfigError("--pairs: give intrinsics per pair in the file (target_intrinsics, current_intrinsics)")
    s = align_pairs(args.pairs, args.out, method=args.method, checkpoint=args.checkpoint,
                    cfg=KeyFlowConfig() if args.no_refine else None,
                    kadfp=_kadfp_config(args))
    for r in s["rows"]:
        e = "-" if r["e_kpa"] is None else f"{r['e_kpa']:.2f} px"
        print(f"{r['name']}: {'aligned' if r['aligned'] else 'not aligned'}, E_kpa {e}, {r['n_keyflow']} key flows")
    median = "-" if s["median_pair_s"] is None else f"{s['median_pair_s']:.2f} s"
    print(f"{s['aligned']}/{s['pairs']} aligned ({s['method']}); model loaded in {s['model_load_s']:.2f} s, "
          f"{median} per pair (median); wrote {args.out}/pairs.csv")
    return 0 if s["aligned"] == s["pairs"] else 3


def cmd_train_kadfp(args: argparse.Namespace) -> int:
    from rephoto.stage2.kadfp import train

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from dataclasses import replace

    from rephoto.stage2.kadfp.config import EncoderKind

    cfg = train.resolve_config(args.preset)
    if args.encoder:  # the Table II ablations: RAFT's CNN encoder, no keypoints loss
        cfg = replace(cfg, model=replace(cfg.model, encoder=EncoderKind(args.encoder)))
    if args.no_kp_loss:
        cfg = replace(cfg, loss=replace(cfg.loss, alpha_kp=0.0))
    if args.hold_out is not None:  # scene folder names that never train ("" holds none out)
        cfg = replace(cfg, data=replace(cfg.data, hold_out=tuple(n for n in args.hold_out.split(",") if n)))
    ckpt = train.train(
        cfg, Path(args.out), data_dirs=[Path(d) for d in args.data], resume=not args.no_resume,
        max_steps=args.max_steps, init=Path(args.init) if args.init else None,
    )
    print(f"checkpoint: {ckpt}")
    return 0


def cmd_train_export(args: argparse.Namespace) -> int:
    from rephoto.stage2.kadfp.checkpoint import export_weights, load_model
    from rephoto.stage2.kadfp.model import count_parameters
    from rephoto.stage2.kadfp.provenance import loss_summary, training_markdown

    src = Path(args.checkpoint)
    model, blob = load_model(src)
    record = {"command": args.command or "", "data": list(args.data), "preset": args.preset or "",
              "wall": args.wall or "", "machine": args.machine or "", "note": args.note or "",
              "parameters": count_parameters(model), "loss": loss_summary(src.parent / "loss_log.jsonl")}
    out = export_weights(model, blob, Path(args.out), training=record)
    record["size_mb"] = round(out.stat().st_size / 1e6, 2)
    md = out.with_name("TRAINING.md")
    md.write_text(training_markdown(record))
    print(f"inference weights: {out} ({record['size_mb']} MB, step {blob.get('step')}); how: {md}")
    return 0


def register(sub: Any) -> None:
    """``align`` and ``train kadfp|export``."""
    al = add(sub, "align", cmd_align, "dense flow, key flow and E_kpa between a target photo and a current view")
    al.add_argument("target", nargs="?")
    al.add_argument("current", nargs="?")
    al.add_argument("--pairs", default=None, metavar="FILE.csv",
                    help="align every pair of a CSV file (target,current[,name,target_intrinsics,"
                         "current_intrinsics]) with one model load, into --out/NAME/")
    al.add_argument("--out", required=True)
    al.add_argument("--method", default="kadfp", choices=["kadfp", "dis", "sift"])
    al.add_argument("--checkpoint", default=None, help="KADFP weights (default: the shipped checkpoint)")
    al.add_argument("--no-refine", action="store_true",
                    help="key flow on the raw flow ends (the paper's rule), without the Lucas–Kanade "
                         "refinement at keypoints that KADFP uses by default")
    al.add_argument("--no-fuse", action="store_true",
                    help="KADFP's dense flow as the network gives it, without the per-pixel fusion with DIS")
    al.add_argument("--runtime", default="auto", choices=["auto", "torch", "onnxruntime"],
                    help="where KADFP's network runs (default auto: ONNX Runtime when installed, from an export "
                         "of the checkpoint made at first use and cached, else torch)")
    for who in ("target", "current"):
        al.add_argument(f"--{who}-intrinsics", default=None, metavar="FX,FY,CX,CY",
                        help=f"the {who} camera's intrinsics in its photo's pixels (give both: the current photo "
                             "is put on the target's grid by K_t K_c^-1; else, for photos of different sizes, "
                             "by a similarity fitted to SIFT matches)")

    train = sub.add_parser("train", help="train models").add_subparsers(dest="train_command", required=True)
    tk = add(train, "kadfp", cmd_train_kadfp, "train KADFP (resumes from the checkpoint in --out)")
    tk.add_argument("--preset", default="small")
    tk.add_argument("--out", required=True)
    tk.add_argument("--data", nargs="*", default=[], help="folders of photos for the synthetic-warp losses")
    tk.add_argument("--max-steps", type=int, default=None)
    tk.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    tk.add_argument("--no-resume", action="store_true")
    tk.add_argument("--encoder", choices=("twins", "cnn"), default=None, help="override the preset's feature encoder")
    tk.add_argument("--no-kp-loss", action="store_true", help="train without the keypoints loss (α = 0)")
    tk.add_argument("--init", default=None, help="start from this checkpoint's weights (a new run; same model)")
    tk.add_argument("--hold-out", default=None, metavar="NAME[,NAME...]",
                    help="Strecha-style scene folders that never train (overrides the preset's), e.g. Herz-Jesus-P8")
    te = add(train, "export", cmd_train_export, "strip a training checkpoint to inference weights")
    te.add_argument("checkpoint")
    te.add_argument("--out", required=True)
    te.add_argument("--command", default=None, help="the training command, recorded in the weights")
    te.add_argument("--data", nargs="*", default=[], help="the training data folders, recorded")
    te.add_argument("--preset", default=None, help="the training preset, recorded")
    te.add_argument("--wall", default=None, help="the wall-clock time of the training, recorded")
    te.add_argument("--machine", default=None, help="where it was trained, recorded")
    te.add_argument("--note", default=None, help="a remark for TRAINING.md")
