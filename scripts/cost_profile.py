"""Diagnostic: image-term costs along one extrinsic axis around the truth, on the synthetic scene.

For each offset the proxy is rebuilt under the perturbed extrinsic (colours projected as
``calibrate`` does), then the appearance (colours, exposure) is refitted with the extrinsic held
at that offset. An informative objective has its minimum at offset 0.

Run: ``.venv/bin/python scripts/cost_profile.py [--axis yaw|pitch|roll|tx|ty|tz] [--step 1.0]``
(degrees for rotations, decimetres for translations; about 10 s per offset).
"""
from __future__ import annotations

import argparse
import logging

import numpy as np

from lsq_calib import calibrate as C
from lsq_calib.datasets.synthetic import load_synthetic
from lsq_calib.geometry import se3_exp
from lsq_calib.proxy import build_proxy
from lsq_calib.residuals import APPEARANCE_BLOCKS, EXTRINSIC, proxy_values
from lsq_calib.solver import ParameterBlock, SolverOptions, solve

# tangent index and unit of each axis: [rho (m), phi (rad)] in the camera frame
AXES = {"tx": (0, 0.1), "ty": (1, 0.1), "tz": (2, 0.1),
        "pitch": (3, np.radians(1)), "yaw": (4, np.radians(1)), "roll": (5, np.radians(1))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--axis", choices=sorted(AXES), default="yaw")
    p.add_argument("--step", type=float, default=1.0, help="offset step in axis units (deg or dm)")
    p.add_argument("--scale", type=float, default=0.5, help="pyramid scale of the images")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seq = load_synthetic()
    cfg = C.CalibrationConfig()
    frames = C._select_frames(len(seq), cfg.max_frames)
    image_frames = C.needed_image_frames(frames, cfg.reprojection_offsets, len(seq), True)
    grays = {i: C._gray(seq.image(i)) for i in image_frames}
    scans = {int(i): seq.scan(int(i)) for i in frames}
    index, unit = AXES[args.axis]
    print(f"axis {args.axis}, {len(frames)} frames, scale {args.scale}")
    for k in (-2, -1, 0, 1, 2):
        xi = np.zeros(6)
        xi[index] = k * args.step * unit
        T = se3_exp(xi) @ seq.T_cam_lidar_gt
        proxy = build_proxy(seq, seq.T_world_lidar, T, cfg.proxy)
        problem = C._Problem(seq, seq.T_world_lidar, frames, grays, scans, proxy.means, cfg, args.scale,
                             np.random.default_rng(0))
        terms = C._image_terms(problem, proxy, cfg)
        blocks = {n: ParameterBlock(n, v) for n, v in proxy_values(proxy).items()}
        blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, T)
        first = solve(terms, blocks, list(APPEARANCE_BLOCKS), SolverOptions(max_iterations=0, linear_solver="cgnr"))
        refit = solve(terms, blocks, list(APPEARANCE_BLOCKS),
                      SolverOptions(max_iterations=4, linear_solver="cgnr", cg_rtol=1e-6, cg_maxiter=300))
        terms_txt = ", ".join(f"{name} {cost:.1f}" for name, cost in refit.term_costs.items())
        print(f"offset {k * args.step:+.1f}: cost with projected colours {first.cost:.1f}; "
              f"after refitting appearance {refit.cost:.1f} ({terms_txt})")


if __name__ == "__main__":
    main()
