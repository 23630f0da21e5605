"""Stage 2: KADFP dense flow, key flow + E_kpa, baselines (DIS, SIFT) and ``rephoto align``."""
