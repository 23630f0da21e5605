"""The on-disk format of a folder of posed image pairs, shared by its writer (``rephoto.sim.pairs``) and its
reader (``rephoto.stage2.kadfp.simpairs``), which must not import each other."""

MANIFEST_NAME = "simpairs.json"
FORMAT = "rephoto-simpairs-1"
EVAL_DIR = "eval_only"  # ground-truth flow: read by benchmarks only, never by training
