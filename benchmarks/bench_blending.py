"""Benchmark: ga_blend / lsq_blend over 1,000 frames against DEAP, pygad and scipy per frame.

    python benchmarks/bench_blending.py [--frames 1000] [--deap-frames 50] [--pygad-frames 5]

Inputs: the ICT "paper25" bank (25 whole-face examples, 32 MPEG-4 markers, cm) and the real
Face Cap take driving the 53 ICT shapes (235 frames, tiled to --frames with 0.02 cm marker
noise); without the data folder, a random bank of the same size. DEAP and pygad run the same
GA (population = the 25 examples, tournament of 3 distinct, worst replaced by the arithmetic
crossover of the two best, 70 generations) in a Python loop over frames; they are timed on fewer
frames and scaled linearly to --frames (said in the row name). ``ratio`` = ref_ms / run_ms.
For GA rows ``max_abs_err`` is |median fitness ours - median fitness reference| (cm, different
random streams); for LSQ rows it is the largest weight difference from scipy.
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
from _harness import data_dir, header, row, time_jax, time_ref  # noqa: E402

import facemocap_jax as fm  # noqa: E402


def inputs(frames: int):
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
    t = (t + 0.02 * rng.normal(size=t.shape)).astype(np.float32)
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--deap-frames", type=int, default=50)
    ap.add_argument("--pygad-frames", type=int, default=5)
    ap.add_argument("--slsqp-frames", type=int, default=50)
    args = ap.parse_args()
    n = args.frames
    db, _, t, src = inputs(n)
    b, n0 = feature_matrix(db)
    d = t.reshape(n, -1).astype(np.float64) - n0[None]
    header(("jax", "numpy", "scipy", "deap", "pygad"))
    print(f"# inputs: {src}; K={db.n_examples}, M={db.n_features}, T={n} frames")
    shape = f"T={n} K={db.n_examples} M={db.n_features}"
    key = jax.random.key(0)

    # --- GA, paper settings
    c, ms, ga = time_jax(lambda x: fm.ga_blend(db, x, key=key), t)
    fit = np.asarray(ga.fitness)
    nd = min(args.deap_frames, n)
    t0 = time.perf_counter()
    deap_fit = [deap_ga(b, d[i], seed=i) for i in range(nd)]
    deap_ms = (time.perf_counter() - t0) * 1e3 * n / nd
    row("ga_blend paper", shape, c, ms, f"DEAP x{n}/{nd}", deap_ms,
        abs(np.median(fit[:nd]) - np.median(deap_fit)))
    npg = min(args.pygad_frames, n)
    t0 = time.perf_counter()
    pg_fit = [pygad_ga(b, d[i], seed=i) for i in range(npg)]
    pg_ms = (time.perf_counter() - t0) * 1e3 * n / npg
    row("ga_blend paper", shape, c, ms, f"pygad x{n}/{npg}", pg_ms,
        abs(np.median(fit[:npg]) - np.median(pg_fit)))
    print(f"# GA paper: {n / ms * 1e3:,.0f} frames/s; median fitness on the same frames: ours "
          f"{np.median(fit[:nd]):.4f} vs DEAP {np.median(deap_fit):.4f} ({nd} frames), ours "
          f"{np.median(fit[:npg]):.4f} vs pygad {np.median(pg_fit):.4f} ({npg} frames), cm")
    c8, ms8, ga8 = time_jax(lambda x: fm.ga_blend(db, x, key=key, offspring_per_generation=8), t)
    row("ga_blend parallel x8", shape, c8, ms8, f"DEAP x{n}/{nd}", deap_ms,
        abs(np.median(np.asarray(ga8.fitness)[:nd]) - np.median(deap_fit)))
    print(f"# GA parallel x8: {n / ms8 * 1e3:,.0f} frames/s, median fitness "
          f"{np.median(np.asarray(ga8.fitness)):.4f} cm (paper mode {np.median(fit):.4f})")

    def excess(w, ref_w):
        """Largest fitness excess of ours over the reference (cm); weights may be non-unique."""
        f = np.sqrt(((np.asarray(w, np.float64) @ b - d) ** 2).sum(-1) / db.n_features)
        fr = np.sqrt(((ref_w @ b - d) ** 2).sum(-1) / db.n_features)
        return float(np.max(f - fr))

    # --- least squares
    ref_ms, ref = time_ref(lambda: np.stack([so.lsq_linear(b.T, d[i], bounds=(0, 1),
                                                           method="bvls").x for i in range(n)]),
                           repeat=3)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="box"), t)
    row("lsq_blend box", shape, c, ms, "scipy lsq_linear bvls", ref_ms,
        excess(res.weights, ref))
    print(f"# lsq box: {n / ms * 1e3:,.0f} frames/s, active-set iterations max "
          f"{int(np.max(res.iterations))} mean {float(np.mean(res.iterations)):.1f}, status "
          f"{_status_counts(res.status)}")
    ref_ms, ref = time_ref(lambda: np.stack([so.nnls(b.T, d[i])[0] for i in range(n)]))
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="nonneg"), t)
    row("lsq_blend nonneg", shape, c, ms, "scipy nnls", ref_ms, excess(res.weights, ref))
    print(f"# lsq nonneg: {n / ms * 1e3:,.0f} frames/s, iterations max "
          f"{int(np.max(res.iterations))} mean {float(np.mean(res.iterations)):.2f}, frames past "
          f"the screening {int(np.sum(np.asarray(res.iterations) > 1))}")
    ns = min(args.slsqp_frames, n)
    k = db.n_examples

    def slsqp(i):
        return so.minimize(lambda w: 0.5 * np.sum((w @ b - d[i]) ** 2), np.full(k, 1.0 / k),
                           jac=lambda w: (w @ b - d[i]) @ b.T, method="SLSQP",
                           bounds=[(0, None)] * k,
                           constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1}],
                           options={"ftol": 1e-12, "maxiter": 500}).x

    t0 = time.perf_counter()
    ref = np.stack([slsqp(i) for i in range(ns)])
    sl_ms = (time.perf_counter() - t0) * 1e3 * n / ns
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="convex"), t)
    ours = np.asarray(res.fitness[:ns], np.float64)
    ref_fit = np.sqrt(((ref @ b - d[:ns]) ** 2).sum(-1) / db.n_features)
    row("lsq_blend convex", shape, c, ms, f"SLSQP x{n}/{ns}", sl_ms,
        float(np.max(ours - ref_fit)))
    print(f"# lsq convex: {n / ms * 1e3:,.0f} frames/s, iterations max "
          f"{int(np.max(res.iterations))} mean {float(np.mean(res.iterations)):.2f}, frames past "
          f"the screening {int(np.sum(np.asarray(res.iterations) > 1))}, status "
          f"{_status_counts(res.status)}")
    kk = np.ones((k, 1))
    kkt_ref = np.linalg.pinv(np.block([[b @ b.T, kk], [kk.T, np.zeros((1, 1))]]))

    def affine():
        rhs = np.concatenate([d @ b.T, np.ones((n, 1))], axis=1)
        return (rhs @ kkt_ref.T)[:, :k]

    ref_ms, ref = time_ref(affine)
    c, ms, res = time_jax(lambda x: fm.lsq_blend(db, x, constraint="none"), t)
    row("lsq_blend none", shape, c, ms, "numpy KKT pinv @ T", ref_ms, excess(res.weights, ref))
    print(f"# lsq none: {n / ms * 1e3:,.0f} frames/s; max |w| ours {np.abs(res.weights).max():.3g}"
          f" numpy {np.abs(ref).max():.3g} (ill-conditioned bank: affine weights explode)")
    print("# max_abs_err for LSQ rows: largest per-frame fitness excess over the reference, cm")


if __name__ == "__main__":
    main()
