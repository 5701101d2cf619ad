"""Reconstruction speed: lfscan's sparse L-BFGS-B solve against scipy.optimize.nnls on the same system.

    .venv/bin/python benchmarks/gas_reconstruct.py [--beams 5000] [--repeats 3] [--geometry campaign|random]

World: 32 x 32 x 16 voxels of 4 m (a held-out world of the shipped policy's config). Beams: 5,000
of a plume campaign (`campaign`: the shipped policy's sorties at 5 Hz, as benchmarks/gas_targets.py
flies them) or random 12 m formation beams anywhere in free air (`random`: more voxels crossed).
lfscan minimises misfit + smoothness + ridge + L1 with field and background >= 0 by L-BFGS-B on
scipy.sparse; the peer (`--peer dense`, default) solves the same system's misfit + smoothness + ridge
by a dense Cholesky solve of the normal equations, without the constraints and the L1 term (a
cheaper problem than lfscan's, so the ratio flatters the peer; its field goes negative), or (`--peer nnls`, small --beams only) by Lawson-Hanson NNLS on the
dense stacked matrix with the constraints (the L1 term folded into the right-hand side). Timed: the solve, from
the built system (A) to the solution, the runs alternating; printed: medians, the ratio, and how
close the two solutions are.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def beams_for(geometry: str, m: int, world, gas):
    from gas_targets import fly_campaign, load_policy_by_name

    from lfscan_cli.gas.beams import BeamSimulator
    from lfscan_cli.gas.plume import Plume
    from lfscan_cli.rl.policy import load_policy

    sim = BeamSimulator(Plume(gas, world), world)
    if geometry == "campaign":
        env_config = load_policy(REPO / "policies" / "default").env_config
        pol = load_policy_by_name("default", env_config)
        sorties = 2
        while True:
            t, a, b = fly_campaign(
                pol, env_config, world, sorties=sorties, seed=1, speed_mps=4.0, rate_hz=5.0, t0=1.7e9
            )
            y, ok = sim.measure(t, a, b)
            if ok.sum() >= m:
                break
            sorties *= 2
        return a[ok][:m], b[ok][:m], y[ok][:m]
    rng = np.random.default_rng(0)
    free = np.argwhere(~world.occupied)
    pick = free[rng.integers(0, len(free), 4 * m)]
    a = (pick + rng.uniform(0, 1, pick.shape)) * world.voxel_m
    ang = rng.integers(0, 8, len(a)) * np.pi / 4
    b = a + 12.0 * np.c_[np.cos(ang), np.sin(ang), np.zeros(len(a))]
    y, ok = sim.measure(None, a, b)
    return a[ok][:m], b[ok][:m], y[ok][:m]


def dense_solve(system, config, shape):
    """The same misfit, smoothness and ridge without the sign constraints and without the L1 term (which
    is only bounded for x >= 0: unconstrained, field and background would trade a uniform offset
    forever), by dense Cholesky of the normal equations."""
    from scipy.linalg import cho_factor, cho_solve

    from lfscan_cli.gas.reconstruct import neighbour_differences, noise_estimate_ppm_m, regularisation_weights

    A = system.A.toarray()
    L = system.length_m
    n = A.shape[1]
    noise = config.noise_ppm_m or noise_estimate_ppm_m(system.y_ppm_m, L)
    lam_s, lam_d, lam_1 = regularisation_weights(system.A, config, noise)
    D = neighbour_differences(system.voxels, shape).toarray()
    M = np.hstack([A, L[:, None]])
    H = M.T @ M
    H[:n, :n] += lam_s * (D.T @ D) + lam_d * np.eye(n)
    g = M.T @ system.y_ppm_m
    del lam_1
    z = cho_solve(cho_factor(H), g)
    return z[:-1], float(z[-1])


def nnls_solve(system, config, shape):
    """The same objective and constraints by Lawson-Hanson NNLS on the dense stacked matrix."""
    from scipy.optimize import nnls

    from lfscan_cli.gas.reconstruct import neighbour_differences, noise_estimate_ppm_m, regularisation_weights

    A = system.A.toarray()
    n = A.shape[1]
    noise = config.noise_ppm_m or noise_estimate_ppm_m(system.y_ppm_m, system.length_m)
    lam_s, lam_d, lam_1 = regularisation_weights(system.A, config, noise)
    D = neighbour_differences(system.voxels, shape).toarray()
    M = np.block(
        [
            [A, system.length_m[:, None]],
            [np.sqrt(lam_s) * D, np.zeros((D.shape[0], 1))],
            [np.sqrt(lam_d) * np.eye(n), np.zeros((n, 1))],
        ]
    )
    rhs = np.concatenate([system.y_ppm_m, np.zeros(D.shape[0] + n)])
    c = np.concatenate([np.full(n, lam_1), [0.0]])
    d = rhs - M @ np.linalg.solve(M.T @ M, c)
    z, _ = nnls(M, d, maxiter=50 * (n + 1))
    return z[:-1], float(z[-1])


def objective(system, config, shape, x, bg):
    from lfscan_cli.gas.reconstruct import neighbour_differences, noise_estimate_ppm_m, regularisation_weights

    noise = config.noise_ppm_m or noise_estimate_ppm_m(system.y_ppm_m, system.length_m)
    lam_s, lam_d, lam_1 = regularisation_weights(system.A, config, noise)
    D = neighbour_differences(system.voxels, shape)
    r = system.A @ x + system.length_m * bg - system.y_ppm_m
    dx = D @ x
    return 0.5 * r @ r + 0.5 * lam_s * dx @ dx + 0.5 * lam_d * x @ x + lam_1 * x.sum()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--beams", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--geometry", choices=("campaign", "random"), default="campaign")
    ap.add_argument(
        "--peer",
        choices=("dense", "nnls"),
        default="dense",
        help="dense: the same objective unconstrained by dense Cholesky (NNLS does not finish at 5,000 "
        "beams: Lawson-Hanson on the 32k x 6.8k stacked matrix ran > 10 min); nnls: for small --beams",
    )
    args = ap.parse_args()

    from lfscan_cli.gas.config import GasConfig, SourceConfig, TurbulenceConfig, WindConfig
    from lfscan_cli.gas.reconstruct import ReconstructConfig, build_system_local, solve_system
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world.grid import generate_world

    env_config = load_policy(REPO / "policies" / "default").env_config
    world = generate_world(env_config.world, int(1e9))
    gas = GasConfig(
        sources=(SourceConfig(north_m=50.0, east_m=40.0, height_m=1.0, rate_g_s=1.0),),
        wind=WindConfig(speed_mps=4.0, from_deg=250.0, stability="D"),
        turbulence=TurbulenceConfig(meander_deg=5.0, puff_rel=0.3),
    )
    a, b, y = beams_for(args.geometry, args.beams, world, gas)
    cfg = ReconstructConfig()
    system = build_system_local(a, b, y, world, dilate_vox=cfg.support_vox)
    m, n = system.A.shape
    print(
        f"world {world.shape}, {m} beams ({args.geometry}), {n} unknown voxels + background, nnz(A) {system.A.nnz}"
    )
    t_ours, t_peer = [], []
    x_peer = bg_peer = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        x, bg, nit = solve_system(system, cfg, world.shape)
        t_ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        x_peer, bg_peer = (dense_solve if args.peer == "dense" else nnls_solve)(system, cfg, world.shape)
        t_peer.append(time.perf_counter() - t0)
        print(f"  lfscan {t_ours[-1]:.3f} s ({nit} iterations)   {args.peer} {t_peer[-1]:.3f} s", flush=True)
    mo, mp = float(np.median(t_ours)), float(np.median(t_peer))
    fo = objective(system, cfg, world.shape, x, bg)
    fp = objective(system, cfg, world.shape, np.maximum(x_peer, 0.0), bg_peer)
    peer = "dense Cholesky least squares" if args.peer == "dense" else "scipy.optimize.nnls (dense)"
    print(f"median: lfscan {mo:.3f} s, {peer} {mp:.3f} s: lfscan {mp / mo:.1f}x faster")
    print(
        f"lfscan's objective: lfscan {fo:.6g}, peer clipped at 0 {fp:.6g}; "
        f"background {bg:.4f} vs {bg_peer:.4f} ppm; max |x - x_peer| {np.abs(x - x_peer).max():.3g} ppm "
        f"of a peak {x_peer.max():.3g} ppm; peer values < 0: {int((x_peer < 0).sum())} of {len(x_peer)}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
