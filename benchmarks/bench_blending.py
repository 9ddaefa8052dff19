"""Benchmark: ga_blend / lsq_blend over 1,000 frames against DEAP, pygad and scipy per frame.

    python benchmarks/bench_blending.py [--quick] [--frames 1000] [--deap-frames 50]
        [--pygad-frames 5] [--slsqp-frames 50]

Inputs: the ICT "paper25" bank (25 whole-face examples, 32 MPEG-4 markers, cm) and the
"shapes53" bank (K=53), and the real Face Cap take driving the 53 ICT shapes (235 frames, tiled
to --frames with 0.03 cm = 0.3 mm marker noise, so the targets are off both banks' span and
the unconstrained weights leave [0, 1]: scipy's bvls cannot exit early); without the data
folder, a random bank of the same size (K=25 only). DEAP and pygad run the same
GA (population = the 25 examples, tournament of 3 distinct, worst replaced by the arithmetic
crossover of the two best, 70 generations) in a Python loop over frames; they are timed on fewer
frames and scaled linearly to --frames (said in the row name). ``ratio`` = ref_ms / run_ms.
For GA rows ``max_abs_err`` is |median fitness ours - median fitness reference| (cm, different
random streams); for LSQ rows it is the largest per-frame fitness excess of ours over the
reference (cm; the weights need not be unique). The convex reference for the target is
``lsq_linear(method="bvls")`` on the system with the row ``rho * sum(w) = rho`` appended
(rho = 1e3 ||B||_2: the sum is 1 to ~1e-7), bounds [0, 1].

Targets (issue 11): lsq_blend box and convex >= 100x the bvls loop; ga_blend paper settings
>= 50,000 frames/s.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax  # noqa: E402
import scipy.optimize as so  # noqa: E402
from _harness import data_dir, note, print_table, row, time_jax, time_ref  # noqa: E402

import facemocap_jax as fm  # noqa: E402


def inputs(frames: int, noise: float = 0.03):
    """(bank25, bank53 or None, (frames, M, 3) float32 noisy targets, source text)."""
    root = data_dir()
    rng = np.random.default_rng(0)
    if root is not None and (root / "ict" / "ict_facekit_face.npz").is_file():
        import accuracy_blending as ab

        b25, b53, dense, markers = ab.ground_truth(root)
        src = "ICT paper25 + Face Cap"
    else:
        k, v, m = 25, 2000, 32
        neutral = rng.normal(size=(v, 3))
        ex = neutral[None] + 0.3 * rng.normal(size=(k, v, 3))
        b25 = fm.Databank(neutral.astype(np.float32), ex.astype(np.float32), [[0, 1, 2]],
                          rng.choice(v, m, replace=False), [str(i) for i in range(m)],
                          [str(i) for i in range(k)])
        b53 = None
        markers = np.asarray(fm.blend_features(b25, rng.dirichlet(np.ones(k), 235)
                                               .astype(np.float32)))
        src = "random bank"
    reps = -(-frames // markers.shape[0])
    t = np.tile(markers, (reps, 1, 1))[:frames]
    t = (t + noise * rng.normal(size=t.shape)).astype(np.float32)
    return b25, b53, t, src


def _status_counts(status) -> dict:
    """Frames per fm.Status name."""
    codes, counts = np.unique(np.asarray(status), return_counts=True)
    return {fm.Status(int(c)).name: int(n) for c, n in zip(codes, counts)}


def feature_matrix(db):
    idx = np.asarray(db.feature_idx)
    n0 = np.asarray(db.neutral, np.float64)[idx]
    b = np.asarray(db.examples, np.float64)[:, idx] - n0[None]
    return b.reshape(db.n_examples, -1), n0.reshape(-1)


def deap_ga(b, d, generations=70, tournament=3, seed=0):
    """The paper's steady-state GA with DEAP's individuals/fitness, one frame."""
    from deap import base, creator

    if not hasattr(creator, "BlendFitness"):
        creator.create("BlendFitness", base.Fitness, weights=(-1.0,))
        creator.create("BlendIndividual", list, fitness=creator.BlendFitness)
    rnd = random.Random(seed)
    m = b.shape[1] / 3

    def fit(ind):
        r = np.asarray(ind) @ b - d
        return (float(np.sqrt((r * r).sum() / m)),)

    pop = [creator.BlendIndividual(row_) for row_ in np.eye(b.shape[0]).tolist()]
    for ind in pop:
        ind.fitness.values = fit(ind)
    best = min(pop, key=lambda i: i.fitness.values[0])
    for _ in range(generations):
        picks = rnd.sample(range(len(pop)), tournament)
        picks.sort(key=lambda i: pop[i].fitness.values[0])
        a = rnd.random()
        w1, w2 = pop[picks[0]], pop[picks[1]]
        child = creator.BlendIndividual([a * x + (1 - a) * y for x, y in zip(w1, w2)])
        child.fitness.values = fit(child)
        pop[picks[-1]] = child
        if child.fitness.values[0] < best.fitness.values[0]:
            best = child
    return best.fitness.values[0]


def pygad_ga(b, d, generations=70, tournament=3, seed=0):
    """The same GA in pygad: keep_elitism = P - 1 makes it steady state (one child/generation)."""
    import pygad

    k = b.shape[0]
    m = b.shape[1] / 3

    def fitness(ga, sol, idx):
        r = sol @ b - d
        return -float(np.sqrt((r * r).sum() / m))

    def crossover(parents, offspring_size, ga):
        a = ga.random_generator.random() if hasattr(ga, "random_generator") else random.random()
        return np.asarray([a * parents[0] + (1 - a) * parents[1]] * offspring_size[0])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ga = pygad.GA(num_generations=generations, num_parents_mating=2, fitness_func=fitness,
                      initial_population=np.eye(k), parent_selection_type="tournament",
                      K_tournament=tournament, keep_elitism=k - 1, crossover_type=crossover,
                      mutation_type=None, random_seed=seed, suppress_warnings=True)
        ga.run()
    return -ga.best_solution()[1]


def _excess(b, d, m, w, ref_w):
    """Largest fitness excess of ours over the reference (cm); weights may be non-unique."""
    f = np.sqrt(((np.asarray(w, np.float64) @ b - d) ** 2).sum(-1) / m)
    fr = np.sqrt(((ref_w @ b - d) ** 2).sum(-1) / m)
    return float(np.max(f - fr))


def ga_rows(db, t, d, b, *, deap_frames, pygad_frames, parallel=True) -> list[dict]:
    """The paper's GA and the x8 variant against DEAP and pygad, plus the 50k frames/s target."""
    n = t.shape[0]
    shape = f"T={n} K={db.n_examples} M={db.n_features}"
    key = jax.random.key(0)
    out = []
    c, ms, ga = time_jax(lambda x: fm.ga_blend(db, x, key=key), t)
    fit = np.asarray(ga.fitness)
    fps = f"{n / ms * 1e3:,.0f} frames/s"
    out.append(row("ga_blend paper", shape, c, ms, "target 50k frames/s", n / 50_000 * 1e3,
                   target=1, note=fps))
    refs = {}
    for name, fn, count in (("DEAP", deap_ga, deap_frames), ("pygad", pygad_ga, pygad_frames)):
        k = min(count, n)
        try:
            t0 = time.perf_counter()
            vals = [fn(b, d[i], seed=i) for i in range(k)]
        except ImportError as err:
            note(f"{name} rows skipped: {err} (pip install -e '.[bench]')")
            continue
        ref_ms = (time.perf_counter() - t0) * 1e3 * n / k
        refs[name] = (k, ref_ms, vals)
        out.append(row("ga_blend paper", shape, c, ms, f"{name} x{n}/{k}", ref_ms,
                       abs(np.median(fit[:k]) - np.median(vals)), note=fps))
        note(f"GA paper: {fps}; median fitness ours {np.median(fit[:k]):.4f} vs {name} "
             f"{np.median(vals):.4f} cm ({k} frames)")
    if not parallel or "DEAP" not in refs:
        return out
    nd, deap_ms, deap_fit = refs["DEAP"]
    c8, ms8, ga8 = time_jax(lambda x: fm.ga_blend(db, x, key=key, offspring_per_generation=8), t)
    out.append(row("ga_blend parallel x8", shape, c8, ms8, f"DEAP x{n}/{nd}", deap_ms,
                   abs(np.median(np.asarray(ga8.fitness)[:nd]) - np.median(deap_fit)),
                   note=f"{n / ms8 * 1e3:,.0f} frames/s"))
    note(f"GA parallel x8: median fitness {np.median(np.asarray(ga8.fitness)):.4f} cm (paper "
         f"mode {np.median(fit):.4f})")
    return out


def lsq_rows(db, t, *, slsqp_frames, quick=False) -> list[dict]:
    """lsq_blend box / convex / nonneg / none against scipy (bvls, nnls, SLSQP) and numpy."""
    n = t.shape[0]
    b, n0 = feature_matrix(db)
    d = t.reshape(n, -1).astype(np.float64) - n0[None]
    k, m = db.n_examples, db.n_features
    shape = f"T={n} K={k} M={m}"
    rep = 1 if quick else 3
    out = []
    unc = np.linalg.lstsq(b.T, d.T, rcond=None)[0].T
    note(f"lsq K={k}: unconstrained weights outside [0, 1]: {np.mean((unc < 0) | (unc > 1)):.0%}")

    def bvls(a_mat, rhs):
        return np.stack([so.lsq_linear(a_mat, r, bounds=(0, 1), method="bvls").x for r in rhs])

    # --- box
    ref_ms, ref = time_ref(lambda: bvls(b.T, d), repeat=rep, warmup=0 if quick else 1)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="box"), t)
    out.append(row("lsq_blend box", shape, c, ms, "scipy lsq_linear bvls", ref_ms,
                   _excess(b, d, m, res.weights, ref), target=100,
                   note=f"{n / ms * 1e3:,.0f} frames/s"))
    note(f"lsq box K={k}: active-set iterations max {int(np.max(res.iterations))} mean "
         f"{float(np.mean(res.iterations)):.1f}, status {_status_counts(res.status)}")
    # --- convex: bvls with the sum-to-one row, and SLSQP on a subset
    rho = 1e3 * np.linalg.norm(b, 2)
    a_cvx = np.vstack([b.T, np.full((1, k), rho)])
    d_cvx = np.concatenate([d, np.full((n, 1), rho)], axis=1)
    ref_ms, ref = time_ref(lambda: bvls(a_cvx, d_cvx), repeat=rep, warmup=0 if quick else 1)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="convex"), t)
    out.append(row("lsq_blend convex", shape, c, ms, "scipy bvls + sum row", ref_ms,
                   _excess(b, d, m, res.weights, ref), target=100,
                   note=f"{n / ms * 1e3:,.0f} frames/s"))
    note(f"lsq convex K={k}: bvls reference sum(w) - 1 at most {np.abs(ref.sum(1) - 1).max():.1e};"
         f" ours: iterations max {int(np.max(res.iterations))} mean "
         f"{float(np.mean(res.iterations)):.2f}, status {_status_counts(res.status)}")
    ns = min(slsqp_frames, n)

    def slsqp(i):
        return so.minimize(lambda w: 0.5 * np.sum((w @ b - d[i]) ** 2), np.full(k, 1.0 / k),
                           jac=lambda w: (w @ b - d[i]) @ b.T, method="SLSQP",
                           bounds=[(0, None)] * k,
                           constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1}],
                           options={"ftol": 1e-12, "maxiter": 500}).x

    t0 = time.perf_counter()
    ref = np.stack([slsqp(i) for i in range(ns)])
    sl_ms = (time.perf_counter() - t0) * 1e3 * n / ns
    ours = np.asarray(res.fitness[:ns], np.float64)
    ref_fit = np.sqrt(((ref @ b - d[:ns]) ** 2).sum(-1) / m)
    out.append(row("lsq_blend convex", shape, c, ms, f"SLSQP x{n}/{ns}", sl_ms,
                   float(np.max(ours - ref_fit))))
    if quick:
        return out
    # --- nonneg
    ref_ms, ref = time_ref(lambda: np.stack([so.nnls(b.T, r)[0] for r in d]), repeat=rep + 2)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="nonneg"), t)
    out.append(row("lsq_blend nonneg", shape, c, ms, "scipy nnls", ref_ms,
                   _excess(b, d, m, res.weights, ref), note=f"{n / ms * 1e3:,.0f} frames/s"))
    # --- none (affine: sum to one, unbounded)
    kk = np.ones((k, 1))
    kkt_ref = np.linalg.pinv(np.block([[b @ b.T, kk], [kk.T, np.zeros((1, 1))]]))

    def affine():
        rhs = np.concatenate([d @ b.T, np.ones((n, 1))], axis=1)
        return (rhs @ kkt_ref.T)[:, :k]

    ref_ms, ref = time_ref(affine)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="none"), t)
    out.append(row("lsq_blend none", shape, c, ms, "numpy KKT pinv @ T", ref_ms,
                   _excess(b, d, m, res.weights, ref), note=f"{n / ms * 1e3:,.0f} frames/s"))
    return out


def rows(quick: bool = False, *, frames=None, deap_frames=None, pygad_frames=None,
         slsqp_frames=None) -> list[dict]:
    """GA rows on the paper25 bank, LSQ rows on paper25 and shapes53.

    ``quick``: 100 frames, the paper GA only, the paper25 bank only, box and convex only.
    """
    n = frames or (100 if quick else 1000)
    db, b53, t, src = inputs(n)
    b, n0 = feature_matrix(db)
    d = t.reshape(n, -1).astype(np.float64) - n0[None]
    note(f"blending inputs: {src}; K={db.n_examples}"
         + (f" and {b53.n_examples}" if b53 is not None else "")
         + f", M={db.n_features}, T={n} frames, noise 0.3 mm")
    out = ga_rows(db, t, d, b, deap_frames=deap_frames or (3 if quick else 50),
                  pygad_frames=pygad_frames or (1 if quick else 5), parallel=not quick)
    for bank in ((db,) if quick else (db, b53)):
        if bank is not None:
            out += lsq_rows(bank, t, slsqp_frames=slsqp_frames or (5 if quick else 50),
                            quick=quick)
    note("max_err for LSQ rows: largest per-frame fitness excess over the reference, cm; for GA "
         "rows |median fitness ours - median fitness reference|, cm")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--deap-frames", type=int, default=None)
    ap.add_argument("--pygad-frames", type=int, default=None)
    ap.add_argument("--slsqp-frames", type=int, default=None)
    a = ap.parse_args()
    print_table(rows(a.quick, frames=a.frames, deap_frames=a.deap_frames,
                     pygad_frames=a.pygad_frames, slsqp_frames=a.slsqp_frames),
                modules=("jax", "numpy", "scipy", "deap", "pygad"))


if __name__ == "__main__":
    main()
