"""Reproduce the AKF design table of docs/METHOD.md: radial sweeps on DN per configuration.

    python benchmarks/bench_akf_choices.py [--executions 50]

For each filter configuration prints mean SSE and APE at r = 0 and r = 0.5 of θ = r·e1, and
whether both increase with r over the sweep.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from perception.akf import AKFConfig
from tuner.sweep import RADII, radial_sweep
from tuner.systems import SimSystem

#: Q held at the bound (floor = cap) and no gap rule, unless a configuration says otherwise
_OLD = {"q_floor_scale": 1.0, "gap_steps": None}

CONFIGS: dict[str, AKFConfig] = {
    "eq12_free_q_small_floor": AKFConfig(
        r_method="residual", q_floor_scale=0.01, q_ceiling_scale=None, gap_steps=None
    ),
    "innovation_free_q": AKFConfig(r_method="innovation", q_ceiling_scale=None, **_OLD),
    "innovation_q_band_0.5_1": AKFConfig(r_method="innovation", q_floor_scale=0.5,
                                         gap_steps=None),
    "innovation_q_band": AKFConfig(r_method="innovation", **_OLD),
    "lag_free_q": AKFConfig(r_method="lag", q_ceiling_scale=None, **_OLD),
    "lag_q_at_bound": AKFConfig(r_method="lag", **_OLD),
    "lag_q_band_0.3_1_no_gap_rule": AKFConfig(r_method="lag", q_floor_scale=0.3,
                                              gap_steps=None),
    "chosen_lag_q_band_0.3_1_gap_rule": AKFConfig(),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--executions", type=int, default=50)
    args = ap.parse_args()
    out = {}
    for name, cfg in CONFIGS.items():
        res = radial_sweep(SimSystem(model="DN", akf=cfg), RADII, args.executions, seed=0)
        i5 = res["r"].index(0.5)
        out[name] = {
            "sse_r0": res["sse"][0],
            "ape_r0": res["ape"][0],
            "sse_r0.5": res["sse"][i5],
            "ape_r0.5": res["ape"][i5],
            "both_increase": bool(
                np.all(np.diff(res["sse"]) > 0) and np.all(np.diff(res["ape"]) > 0)
            ),
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
