"""Per-call cost of sixd_infer.pnp on one core: fast path, fallback, and a cv2.solvePnP baseline.

    python benchmarks/bench_pnp.py              # timing table (N=128, M=5), median of --reps runs
    python benchmarks/bench_pnp.py --sweep      # accuracy/time of minimal solver x threshold x iterations
    python benchmarks/bench_pnp.py --multi      # solve_multi on ../shared/data/pnp_tless

Scenes are synthetic LM-O-like: K of LM-O, object centre at t = (50, -30, 900) mm, N 3D keypoints
uniform in a 100 mm box, random rotations, Gaussian pixel noise, gross outliers uniform over the
object's neighbourhood. The baseline is plain cv2.solvePnP(SOLVEPNP_ITERATIVE) on the same N points.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from sixd_infer import pnp  # noqa: E402
from sixd_infer.pnp import project, rotation_error_deg, solve_multi, solve_pnp  # noqa: E402

from sixd_infer.objects import LMO_K as K_LMO  # noqa: E402
T_LMO = np.array([50.0, -30.0, 900.0])


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def scene(rng, n=128, noise_px=1.0, outlier_frac=0.0):
    """(R, t, X (n,3), uv (n,2), inlier mask) for one synthetic view."""
    R = random_rotation(rng)
    X = rng.uniform(-50, 50, (n, 3))
    uv = project(X, R, T_LMO, K_LMO) + rng.normal(0, noise_px, (n, 2))
    out = rng.permutation(n)[: int(round(outlier_frac * n))]
    c = uv.mean(axis=0)
    uv[out] = c + rng.uniform(-120, 120, (len(out), 2))
    inl = np.ones(n, bool)
    inl[out] = False
    return R, T_LMO.copy(), X, uv, inl


def corrupted_mean_scene(rng, n=128, m=5, noise_px=1.0, bad_frac=0.4):
    """Each of the m sample sets is right on a random (1-bad_frac) of the keypoints and grossly wrong
    on the rest, so their mean is wrong almost everywhere (right only where all m are right)."""
    R = random_rotation(rng)
    X = rng.uniform(-50, 50, (n, 3))
    uv = project(X, R, T_LMO, K_LMO)
    samples = uv[None] + rng.normal(0, noise_px, (m, n, 2))
    bad = rng.random((m, n)) < bad_frac
    samples[bad] = uv.mean(axis=0) + rng.uniform(-120, 120, (int(bad.sum()), 2))
    return R, T_LMO.copy(), X, samples.mean(axis=0), samples


def median_ms(fn, reps, clock=time.thread_time):
    """Median ms per call. Default clock: this thread's CPU time, so a busy shared machine (other
    processes on the same cores) inflates it far less than wall time; pass time.perf_counter for wall."""
    fn()  # warm-up
    ts = []
    for _ in range(reps):
        t0 = clock()
        fn()
        ts.append(clock() - t0)
    return 1e3 * float(np.median(ts))


def timing_table(reps: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = []
    cases = [("clean, 1 px", 0.0), ("1 px + 30% outliers", 0.3), ("1 px + 50% outliers", 0.5)]
    for name, frac in cases:
        R, t, X, uv, _ = scene(rng, 128, 1.0, frac)
        samples = uv[None] + rng.normal(0, 1.0, (5, 128, 2))
        rows.append(_row(f"fast path, {name}", R, t, X, uv, samples, reps))
    R, t, X, mean, samples = corrupted_mean_scene(rng)
    rows.append(_row("fallback, mean corrupted (M=5)", R, t, X, mean, samples, reps))
    print(f"one core (cv2.setNumThreads(1)), N=128, M=5, median of {reps} calls, OpenCV {cv2.__version__}")
    print(f"{'case':34s} {'path':8s} {'cpu ms':>7s} {'wall ms':>7s} {'base cpu':>8s} {'ratio':>6s} "
          f"{'rot err':>8s} {'t err':>7s}")
    for name, path, cpu, wall, b, er, et in rows:
        print(f"{name:34s} {path:8s} {cpu:7.3f} {wall:7.3f} {b:8.3f} {cpu / b:6.1f} {er:7.3f}d {et:5.2f}mm")
    print("baseline: cv2.solvePnP(SOLVEPNP_ITERATIVE) on the same 128 mean points (no outlier handling); "
          "ratio = cpu ms / baseline cpu ms")


def _row(name, R, t, X, uv, samples, reps):
    base = median_ms(lambda: cv2.solvePnP(X, uv, K_LMO, None, flags=cv2.SOLVEPNP_ITERATIVE), reps)
    res = solve_pnp(uv, X, K_LMO, samples_2d=samples)
    cpu = median_ms(lambda: solve_pnp(uv, X, K_LMO, samples_2d=samples), reps)
    wall = median_ms(lambda: solve_pnp(uv, X, K_LMO, samples_2d=samples), reps, time.perf_counter)
    return name, res.path, cpu, wall, base, rotation_error_deg(R, res.R), float(np.linalg.norm(res.t - t))


def sweep(trials: int, seed: int) -> None:
    """Fast path alone: error in excess of an oracle (LM on the true inliers from the true pose), the
    number of fast-path failures, and CPU ms per call, per minimal solver x noise x outliers x threshold."""
    solvers = {"AP3P": cv2.SOLVEPNP_AP3P, "P3P": cv2.SOLVEPNP_P3P, "EPnP": cv2.SOLVEPNP_EPNP,
               "SQPnP": cv2.SOLVEPNP_SQPNP}
    print(f"{trials} trials per row; d_rot / d_t = error minus the oracle's error")
    print(f"{'solver':6s} {'noise':>5s} {'outl':>5s} {'thr':>4s} {'iters':>5s} {'fail':>5s} "
          f"{'d_rot med/p95 (deg)':>20s} {'d_t med/p95 (mm)':>18s} {'cpu ms med':>10s} {'p95':>6s}")
    for sname, flag in solvers.items():
        for noise in (1.0, 2.0):
            for frac in (0.0, 0.3, 0.5, 0.7):
                for thr in (4.0, 6.0, 8.0):
                    its = (100, 150, 300, 1000) if (sname == "AP3P" and thr == 6.0) else (pnp.FAST_ITERATIONS,)
                    for iters in its:
                        _sweep_cell(sname, flag, noise, frac, thr, iters, trials, seed)


def _sweep_cell(sname, flag, noise, frac, thr, iters, trials, seed):
    rng = np.random.default_rng(seed)
    d_rot, d_t, ts, fails = [], [], [], 0
    for _ in range(trials):
        R, t, X, uv, inl = scene(rng, 128, noise, frac)
        t0 = time.thread_time()
        res = solve_pnp(uv, X, K_LMO, threshold_px=thr, flags=flag, iterations=iters, use_fallback=False)
        ts.append(1e3 * (time.thread_time() - t0))
        Ro, to = pnp._refine_lm(uv[inl], X[inl], K_LMO, R, t)
        if not res.success:
            fails += 1
            continue
        d_rot.append(rotation_error_deg(R, res.R) - rotation_error_deg(R, Ro))
        d_t.append(np.linalg.norm(res.t - t) - np.linalg.norm(to - t))
    q = (lambda a: np.percentile(a, [50, 95]) if len(a) else np.array([np.nan, np.nan]))
    r, tt = q(d_rot), q(d_t)
    print(f"{sname:6s} {noise:5.1f} {frac:5.1f} {thr:4.0f} {iters:5d} {fails:5d} {r[0]:9.3f}/{r[1]:<9.3f}"
          f" {tt[0]:8.2f}/{tt[1]:<8.2f} {np.median(ts):10.2f} {np.percentile(ts, 95):6.2f}")


def multi() -> None:
    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pnp_tless"
    c = np.loadtxt(data / "tless.txt")
    K = np.loadtxt(data / "tless_intrinsics.txt")
    gt = np.loadtxt(data / "tless_poses.txt").reshape(-1, 3, 4)
    for it in (500, 1000, 2000, 3000):
        for mi in (2, 3, 5):
            t0 = time.perf_counter()
            out = solve_multi(c[:, :2], c[:, 2:], K, max_instances=mi, iterations=it)
            ms = 1e3 * (time.perf_counter() - t0)
            desc = []
            for r in out:
                errs = [(rotation_error_deg(g[:, :3], r.R), float(np.linalg.norm(g[:, 3] - r.t))) for g in gt]
                j = int(np.argmin([e[0] / 10 + e[1] / 20 for e in errs]))
                tag = f"GT{j}" if errs[j][0] < 30 else f"no GT (t={np.round(r.t).astype(int).tolist()}), nearest GT{j}"
                desc.append(f"{r.n_inliers} pts: {tag} {errs[j][0]:.1f}deg/{errs[j][1]:.1f}mm")
            print(f"iterations={it:4d} max_instances={mi} {ms:6.0f} ms | " + " | ".join(desc))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--multi", action="store_true")
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    print("command: python " + " ".join(sys.argv))
    if a.sweep:
        sweep(a.trials, a.seed)
    elif a.multi:
        multi()
    else:
        timing_table(a.reps, a.seed)


if __name__ == "__main__":
    main()
