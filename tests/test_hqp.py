"""Tests of the pure-JAX HQP cascade (wbcl_jax.hqp) against a float64 DAQP oracle
(tests/hqp_reference.py) and known answers.

Compile time dominates on CI's two cores, so every random hierarchy is padded to one of two
fixed shapes (5 levels x 24 vars x 48 rows, and 5 x 60 x 120) and all go through one jitted,
vmapped solve per (shape, dtype, warm/cold), in fixed-size chunks.
"""

from __future__ import annotations

import contextlib
import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hqp_reference import reference_solve
from wbcl_jax.hqp import HQPWarmStart, Task, solve

# The default LLVM level (3) for this module's programs: conftest.py compiles the suite at 0, which
# moves float64 answers by rounding enough to matter at this module's 1e-9 oracle tolerances
# (2026-12-17: one 'conflicting' problem's first-level slack 2e-6 instead of 1e-9).
HQP_JIT = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 3})

SMALL = (5, 24, 48, 48)          # levels, vars, equality rows, inequality rows
FULL = (5, 60, 120, 120)
KINDS = ("feasible", "conflicting", "infeasible", "rank_deficient", "masked")
N_SMALL_F64, N_FULL_F64 = 490, 10
N_SMALL_F32, N_FULL_F32 = 200, 5


def x64():
    """float64 for a block only (other test files run float32); jax 0.10-0.12 spell it differently."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # pragma: no cover - older jax
    return enable_x64()


# ----------------------------------------------------------------------------- problems

def random_hierarchy(rng, kind, cfg):
    NL, NX, NE, NI = cfg
    nx = int(rng.integers(2, NX + 1))
    L = int(rng.integers(1, NL + 1))
    xs = rng.normal(size=nx)
    levels = []
    for _ in range(L):
        ne = int(rng.integers(0, min(NE, 2 * nx) + 1)) if rng.random() < 0.8 else 0
        ni = int(rng.integers(0, NI + 1)) if rng.random() < 0.7 else 0
        A = rng.normal(size=(ne, nx))
        D = rng.normal(size=(ni, nx))
        if kind == "rank_deficient":
            r = int(rng.integers(1, max(2, nx // 3)))
            if ne:
                A = rng.normal(size=(ne, r)) @ rng.normal(size=(r, nx))
            if ni > 2:
                D[1::3] = D[0::3][: len(D[1::3])]      # duplicated rows
                D[2::5] = 0.0                           # zero rows
            if ne > 2:
                A[1] = A[0]
                A[-1] = 0.0
        if kind == "feasible":
            b = A @ xs
            f = D @ xs + rng.uniform(0, 1, ni)
        else:
            b = rng.normal(size=ne) * 2
            f = rng.normal(size=ni)
        if kind == "infeasible" and ni >= 2:
            D[1] = -D[0]                                # d x <= -1 - r and -d x <= -1
            f[0] = -1.0 - rng.random()
            f[1] = -1.0
        em = np.ones(ne, bool)
        im = np.ones(ni, bool)
        if kind == "masked":
            em = rng.random(ne) < 0.6
            im = rng.random(ni) < 0.6
            if rng.random() < 0.3:
                em[:] = False
                im[:] = False
        levels.append((A, b, D, f, em, im))
    return nx, levels


def pad(nx, levels, cfg):
    NL, NX, NE, NI = cfg
    A = np.zeros((NL, NE, NX)); b = np.zeros((NL, NE)); D = np.zeros((NL, NI, NX)); f = np.zeros((NL, NI))
    em = np.zeros((NL, NE), bool); im = np.zeros((NL, NI), bool)
    for k, (Ak, bk, Dk, fk, emk, imk) in enumerate(levels):
        A[k, : len(bk), :nx] = Ak; b[k, : len(bk)] = bk; D[k, : len(fk), :nx] = Dk; f[k, : len(fk)] = fk
        em[k, : len(bk)] = emk; im[k, : len(fk)] = imk
    return A, b, D, f, em, im


def ref_levels(levels):
    return [(A[em], b[em], D[im], f[im]) for A, b, D, f, em, im in levels]


def make_set(seed, n, cfg):
    rng = np.random.default_rng(seed)
    return [random_hierarchy(rng, KINDS[i % len(KINDS)], cfg) for i in range(n)]


# ----------------------------------------------------------------------------- batched solve

def _one(A, b, D, f, em, im, warm=None, fast=False, fast_iters=0, block=False):
    tasks = [Task(A[k], b[k], D[k], f[k], em[k], im[k]) for k in range(A.shape[0])]
    return solve(tasks, warm_start=warm, fast_path=fast, fast_iters=fast_iters, block_rank=block)


@functools.lru_cache(maxsize=None)
def _batched(warm: bool, dtype: str, fast: bool = False, fast_iters: int = 0, block: bool = False):
    del dtype  # part of the cache key: one compiled function per precision
    if block:
        return HQP_JIT(jax.vmap(functools.partial(_one, block=True)))
    if fast:
        return HQP_JIT(jax.vmap(functools.partial(_one, fast=True, fast_iters=fast_iters)))
    if warm:
        def warm_one(A, b, D, f, em, im, wa, wv):
            ws = HQPWarmStart(tuple(wa[k] for k in range(wa.shape[0])), tuple(wv[k] for k in range(wv.shape[0])))
            return _one(A, b, D, f, em, im, ws)
        return HQP_JIT(jax.vmap(warm_one))
    return HQP_JIT(jax.vmap(_one))


def solve_batch(padded, dtype, warm=None, fast=False, fast_iters=0, block=False):
    """padded: list of pad() tuples. warm: None or (wa, wv) arrays (n, NL, NI). Returns numpy pytree.
    Chunks are small for the big shape: under vmap a while_loop runs as long as its slowest member."""
    npdt = np.float64 if dtype == "f64" else np.float32
    n = len(padded)
    CHUNK = 40 if padded[0][0].shape[-1] <= SMALL[1] else 5
    outs = []
    ctx = x64() if dtype == "f64" else contextlib.nullcontext()
    with ctx:
        for s in range(0, n, CHUNK):
            idx = list(range(s, min(s + CHUNK, n)))
            idx += [idx[-1]] * (CHUNK - len(idx))             # fixed chunk shape: one compile
            args = [np.stack([padded[i][j] for i in idx]) for j in range(6)]
            args = [a.astype(npdt) if a.dtype != bool else a for a in args]
            if warm is None:
                r = _batched(False, dtype, fast, fast_iters, block)(*args)
            else:
                wa = np.stack([warm[0][i] for i in idx]); wv = np.stack([warm[1][i] for i in idx])
                r = _batched(True, dtype)(*args, wa, wv)
            r = jax.tree_util.tree_map(np.asarray, r)
            m = min(CHUNK, n - s)
            outs.append(jax.tree_util.tree_map(lambda a: a[:m], r))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *outs)


def level_norms(res, i, levels):
    """sqrt(|w_k|^2 + |v_k|^2) per real level of problem i."""
    out = []
    for k, (A, b, D, f, em, im) in enumerate(levels):
        w = res.w[k][i][: len(b)]
        v = res.v[k][i][: len(f)]
        out.append(float(np.sqrt(np.sum(w.astype(float) ** 2) + np.sum(v.astype(float) ** 2))))
    return np.array(out)


def ref_norms(ref):
    return np.array([np.sqrt(np.sum(w ** 2) + np.sum(v ** 2)) for w, v in zip(ref["w"], ref["v"])])


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="session")
def problems():
    small = make_set(1, N_SMALL_F64, SMALL)
    full = make_set(2, N_FULL_F64, FULL)
    return dict(small=small, full=full)


@pytest.fixture(scope="session")
def references(problems):
    return {key: [reference_solve(ref_levels(lv)) for _, lv in probs] for key, probs in problems.items()}


@pytest.fixture(scope="session")
def padded(problems):
    return dict(small=[pad(nx, lv, SMALL) for nx, lv in problems["small"]],
                full=[pad(nx, lv, FULL) for nx, lv in problems["full"]])


@pytest.fixture(scope="session")
def results_f64(padded):
    return {key: solve_batch(p, "f64") for key, p in padded.items()}


@pytest.fixture(scope="session")
def results_f32(padded):
    return dict(small=solve_batch(padded["small"][:N_SMALL_F32], "f32"),
                full=solve_batch(padded["full"][:N_FULL_F32], "f32"))


# ----------------------------------------------------------------------------- reference agreement

def _agreement(problems, references, results, key, n, rtol):
    bad = []
    for i in range(n):
        nx, lv = problems[key][i]
        ours = level_norms(results[key], i, lv)
        ref = ref_norms(references[key][i])
        err = np.abs(ours - ref) / (1.0 + ref)
        if np.any(err > rtol) or not np.all(np.isfinite(ours)):
            bad.append((key, i, KINDS[i % 5], ours.round(9).tolist(), ref.round(9).tolist()))
    return bad


def test_reference_count_and_coverage(problems):
    n = len(problems["small"]) + len(problems["full"])
    assert n >= 500
    levels = [len(lv) for _, lv in problems["small"] + problems["full"]]
    assert set(levels) == {1, 2, 3, 4, 5}
    assert max(nx for nx, _ in problems["full"]) >= 55
    assert max(len(f) for _, lv in problems["full"] for (_, _, _, f, _, _) in lv) >= 100


def test_slack_norms_match_reference_f64(problems, references, results_f64):
    bad = _agreement(problems, references, results_f64, "small", N_SMALL_F64, 1e-6)
    bad += _agreement(problems, references, results_f64, "full", N_FULL_F64, 1e-6)
    assert not bad, bad[:5]


def test_slack_norms_match_reference_f32(problems, references, results_f32):
    bad = _agreement(problems, references, results_f32, "small", N_SMALL_F32, 1e-3)
    bad += _agreement(problems, references, results_f32, "full", N_FULL_F32, 1e-3)
    assert not bad, bad[:5]


@pytest.fixture(scope="session")
def results_block(padded):
    """The block rank update (``block_rank=True``, the GPU's default) on the same problems."""
    return {("f64", k): solve_batch(p, "f64", block=True) for k, p in padded.items()} | {
        ("f32", "small"): solve_batch(padded["small"][:N_SMALL_F32], "f32", block=True),
        ("f32", "full"): solve_batch(padded["full"][:N_FULL_F32], "f32", block=True)}


@pytest.mark.parametrize("dtype", ["f64", "f32"])
def test_block_rank_matches_reference(problems, references, results_f64, results_block, dtype):
    """Adding each level's equality rows as one block (one eigh, linalg.append_rows_block) gives the
    oracle's slack norms at the same tolerances as row-by-row Gram-Schmidt, the same held rank
    in float64, status ok and finite x."""
    n = dict(f64=(N_SMALL_F64, N_FULL_F64), f32=(N_SMALL_F32, N_FULL_F32))[dtype]
    rtol = 1e-6 if dtype == "f64" else 1e-3
    res = {k: results_block[(dtype, k)] for k in ("small", "full")}
    bad = _agreement(problems, references, res, "small", n[0], rtol)
    bad += _agreement(problems, references, res, "full", n[1], rtol)
    assert not bad, bad[:5]
    for k in ("small", "full"):
        assert np.all(np.isfinite(res[k].x))
        if dtype == "f64":
            assert np.all(res[k].status == 0)
            np.testing.assert_array_equal(res[k].rank, results_f64[k].rank)


def test_status_ok_and_finite(results_f64, results_f32):
    for res in list(results_f64.values()) + list(results_f32.values()):
        assert np.all(np.isfinite(res.x))
        assert all(np.all(np.isfinite(w)) for w in res.w) and all(np.all(np.isfinite(v)) for v in res.v)
    assert np.all(results_f64["small"].status == 0) and np.all(results_f64["full"].status == 0)
    # float32 may hit the iteration bound on a rare ill-conditioned level (still accurate above).
    assert np.mean(results_f32["small"].status == 0) >= 0.97


def test_x_matches_reference_min_norm_f64(problems, references, results_f64):
    # With the final minimum-norm level x itself is unique, so it must match too.
    for key in ("small", "full"):
        for i, (nx, lv) in enumerate(problems[key]):
            xr = references[key][i]["x"]
            x = results_f64[key].x[i]
            assert np.max(np.abs(x[:nx] - xr)) <= 1e-4 * (1 + np.max(np.abs(xr))), (key, i)
            assert np.all(x[nx:] == 0.0)


def test_kkt_residuals_f64(problems, results_f64):
    """At the returned x every level k is optimal for its own problem: the gradient of
    1/2 |A_k x - b_k|^2 + 1/2 |v_k|^2 is balanced by the higher equality rows (free multipliers)
    and the higher inequality rows tight at their frozen bound (non-negative multipliers)."""
    from scipy.optimize import nnls
    worst = 0.0
    for i, (nx, lv) in enumerate(problems["small"][:120]):
        x = results_f64["small"].x[i][:nx]
        E, G = np.zeros((0, nx)), np.zeros((0, nx))
        for A, b, D, f, em, im in lv:
            A, b, D, f = A[em], b[em], D[im], f[im]
            s = D @ x - f
            g = A.T @ (A @ x - b) + D.T @ np.maximum(s, 0.0)
            if len(g):
                tight = np.zeros((0, nx)) if len(G) == 0 else G[np.abs(G @ x - Gh) <= 1e-7 * (1 + np.abs(Gh))]
                M = np.vstack([E, -E, tight]).T                     # g + M mu = 0, mu >= 0
                if M.shape[1]:
                    mu, res = nnls(-M, g, maxiter=50 * M.shape[1])
                else:
                    res = np.linalg.norm(g)
                rel = res / (1.0 + np.linalg.norm(A.T @ b) + np.linalg.norm(A.T @ A @ x) + np.linalg.norm(D) * (1 + np.linalg.norm(x)))
                worst = max(worst, rel)
            E = np.vstack([E, A])
            Gh = np.concatenate([Gh, np.maximum(f, D @ x)]) if len(G) else np.maximum(f, D @ x)
            G = np.vstack([G, D])
    assert worst <= 1e-7, worst


# ----------------------------------------------------------------------------- properties

def test_vmap_equals_python_loop(padded, results_f64):
    one = HQP_JIT(_one)
    with x64():
        for i in range(6):
            r = jax.tree_util.tree_map(np.asarray, one(*[jnp.asarray(a) for a in padded["small"][i]]))
            np.testing.assert_allclose(r.x, results_f64["small"].x[i], rtol=1e-9, atol=1e-9)
            for k in range(SMALL[0]):
                np.testing.assert_allclose(r.w[k], results_f64["small"].w[k][i], rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(r.v[k], results_f64["small"].v[k][i], rtol=1e-9, atol=1e-9)


def _tight(p, x, rel=1e-6):
    A, b, D, f, em, im = p
    return bool(np.any(im & (np.einsum("lmn,n->lm", D, x) - f > -rel * (1 + np.abs(f)))))


@pytest.mark.parametrize("dtype", ["f64", "f32"])
def test_fast_path_exact_where_it_answers(padded, results_f64, results_f32, dtype):
    """The checked equality cascade answers exactly the problems whose solution has no tight or
    violated inequality row, and agrees with the active-set solver everywhere (batched rule and
    unbatched cond alike)."""
    n = 150 if dtype == "f64" else 100
    probs = padded["small"][:n]
    ref = (results_f64 if dtype == "f64" else results_f32)["small"]
    r = solve_batch(probs, dtype, fast=True)
    answered = (r.iterations.sum(axis=1) == 0) & (r.final_iterations == 0)
    assert answered.sum() >= 15, answered.sum()
    tol = 1e-8 if dtype == "f64" else 2e-3
    scale = 1 + np.abs(ref.x[:n]).max(axis=1)
    np.testing.assert_array_less(np.abs(r.x - ref.x[:n]).max(axis=1) / scale, tol)
    tight = np.array([_tight(p, ref.x[i]) for i, p in enumerate(probs)])
    assert not np.any(answered & tight), "fast path answered a problem with a binding inequality"
    missed = ~answered & ~tight
    assert missed.sum() <= max(1, n // 100), f"fast path refused {missed.sum()} problems with no binding row"
    if dtype == "f64":
        one = HQP_JIT(functools.partial(_one, fast=True))
        with x64():
            for i in [int(j) for j in np.flatnonzero(answered)[:2]] + [int(np.flatnonzero(~answered)[0])]:
                ri = one(*[jnp.asarray(a) for a in probs[i]])
                np.testing.assert_allclose(np.asarray(ri.x), r.x[i], rtol=1e-9, atol=1e-9)
                assert (int(np.sum(ri.iterations)) == 0) == bool(answered[i])


@pytest.mark.parametrize("dtype", ["f64"])
def test_pdas_fast_path_exact_where_it_answers(padded, results_f64, results_f32, dtype):
    """With ``fast_iters`` the primal-dual guess (``fast.guessed_cascade``) also answers problems
    whose inequalities bind, and every answer, from whichever path, equals the active-set
    solver's. Several calls of one compiled batch: the float64 program once hung XLA's CPU
    runtime on its second call (see ``wbcl_jax/_xla_cpu.py``). float64 only (the path is off
    by default; "f32" passed here on the CPU, 28 s of the suite's time): add it back when it is on."""
    n = 160 if dtype == "f64" else 80
    probs = padded["small"][:n]
    ref = (results_f64 if dtype == "f64" else results_f32)["small"]
    eq_only = solve_batch(probs, dtype, fast=True)
    r = solve_batch(probs, dtype, fast=True, fast_iters=3)
    answered = lambda r: (r.iterations.sum(axis=1) == 0) & (r.final_iterations == 0)
    tight = np.array([_tight(p, ref.x[i]) for i, p in enumerate(probs)])
    # The guess answers a good share of the problems with a binding row, which the equality
    # cascade never answers (random stacks: about half of them on the CPU checks).
    assert (answered(r) & tight).sum() >= tight.sum() // 4, ((answered(r) & tight).sum(), tight.sum())
    assert np.all(answered(r) >= answered(eq_only))
    tol = 1e-8 if dtype == "f64" else 2e-3
    scale = 1 + np.abs(ref.x[:n]).max(axis=1)
    np.testing.assert_array_less(np.abs(r.x - ref.x[:n]).max(axis=1) / scale, tol)
    for k in range(SMALL[0]):
        wscale = 1 + np.abs(ref.w[k][:n]).max(axis=1)
        np.testing.assert_array_less(np.abs(r.w[k] - ref.w[k][:n]).max(axis=1) / wscale, tol)


def test_fast_path_compacted_batch_equals_loop(padded, results_f64):
    """A batch where only a few problems need the active set (the compacted branch of the batching
    rule: they are gathered, solved, scattered back) equals the per-problem answers."""
    r0 = results_f64["small"]
    probs = padded["small"][:150]
    tight = np.array([_tight(p, r0.x[i]) for i, p in enumerate(probs)])
    easy, hard = np.flatnonzero(~tight)[:14], np.flatnonzero(tight)[:2]
    # 40 members, the chunk size the fast-path tests compiled (their program is reused): the 14
    # easy problems cycled, the 2 hard ones at 7 and 39.
    order = [int(i) for i in np.resize(easy, 38)]
    order.insert(7, int(hard[0])); order.append(int(hard[1]))
    with x64():
        args = [np.stack([probs[i][j] for i in order]) for j in range(6)]
        def tiers(A, b, D, f, em, im):  # K = 1, 4, 20 of 40: the 2 refused go to the K = 4 sub-batch
            return solve([Task(A[k], b[k], D[k], f[k], em[k], im[k]) for k in range(A.shape[0])],
                         fast_path=True, compact=(0.5, 1 / 40, 0.1))
        runs = [_batched(False, "f64", True, 0, False)(*args), HQP_JIT(jax.vmap(tiers))(*args)]
    for r in runs:
        r = jax.tree_util.tree_map(np.asarray, r)
        answered = (r.iterations.sum(axis=1) == 0) & (r.final_iterations == 0)
        assert answered.sum() == 38
        np.testing.assert_allclose(r.x, r0.x[order], rtol=1e-8, atol=1e-8)
        for k in range(SMALL[0]):
            np.testing.assert_allclose(r.w[k], r0.w[k][order], rtol=1e-8, atol=1e-8)


def test_warm_start_equals_cold_start(padded, results_f64):
    """Warm-start a slightly perturbed copy of each problem (the next control step) from the
    solution of the original: same answer as solving it cold, in fewer iterations."""
    n = 120
    rng = np.random.default_rng(7)
    pert = []
    for A, b, D, f, em, im in padded["small"][:n]:
        pert.append((A, b + 1e-3 * rng.normal(size=b.shape) * (b != 0), D, f + 1e-3 * rng.normal(size=f.shape) * (f != 0), em, im))
    r0 = results_f64["small"]
    wa = np.stack([np.stack([r0.active[k][i] for k in range(SMALL[0])]) for i in range(n)])
    wv = np.stack([np.stack([r0.v[k][i] > 0 for k in range(SMALL[0])]) for i in range(n)])
    cold = solve_batch(pert, "f64")
    warm = solve_batch(pert, "f64", warm=(wa, wv))
    scale = 1 + np.abs(cold.x).max(axis=1, keepdims=True)
    assert np.max(np.abs(warm.x - cold.x) / scale) <= 1e-5
    for k in range(SMALL[0]):
        nc = np.sqrt((cold.w[k] ** 2).sum(1) + (cold.v[k] ** 2).sum(1))
        nw = np.sqrt((warm.w[k] ** 2).sum(1) + (warm.v[k] ** 2).sum(1))
        assert np.max(np.abs(nc - nw) / (1 + nc)) <= 1e-7
    assert np.all(warm.status == 0)
    it_cold = cold.iterations.sum(1) + cold.final_iterations
    it_warm = warm.iterations.sum(1) + warm.final_iterations
    assert it_warm.mean() < 0.8 * it_cold.mean(), (it_warm.mean(), it_cold.mean())


def test_lower_levels_never_degrade_higher(problems, padded, results_f64):
    """Truncating the stack after level k (masking the levels below) leaves levels <= k unchanged."""
    n = 40
    trunc, meta = [], []
    for i in range(n):
        nx, lv = problems["small"][i]
        for k in range(len(lv) - 1):
            A, b, D, f, em, im = (a.copy() for a in padded["small"][i])
            em[k + 1:] = False
            im[k + 1:] = False
            trunc.append((A, b, D, f, em, im)); meta.append((i, k))
    rt = solve_batch(trunc, "f64")
    for j, (i, k) in enumerate(meta):
        lv = problems["small"][i][1]
        full = level_norms(results_f64["small"], i, lv)[: k + 1]
        part = level_norms(rt, j, lv)[: k + 1]
        assert np.all(full <= part * (1 + 1e-7) + 1e-7), (i, k, full, part)
        assert np.allclose(full, part, rtol=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------- known answers

def test_equality_stack_is_recursive_pseudo_inverse():
    rng = np.random.default_rng(3)
    nx = 12
    with x64():
        for trial in range(3):
            levels = [(rng.normal(size=(m, nx)), rng.normal(size=m)) for m in (4, 5, 6)]
            levels[1][0][2] = levels[0][0][0]                  # a row already fixed above
            x, N = np.zeros(nx), np.eye(nx)
            for A, b in levels:
                AN = A @ N
                x = x + np.linalg.pinv(AN, rcond=1e-10) @ (b - A @ x)
                N = N - np.linalg.pinv(AN, rcond=1e-10) @ AN
            z = jnp.zeros((0, nx))
            r = HQP_JIT(solve)([Task(jnp.asarray(A), jnp.asarray(b), z, jnp.zeros(0)) for A, b in levels])
            np.testing.assert_allclose(np.asarray(r.x), x, atol=1e-8)
            assert int(r.status) == 0 and int(r.rank) == nx


def test_box_above_target_is_clipped_target():
    rng = np.random.default_rng(4)
    nx = 9
    lo, hi = -rng.uniform(0.1, 1, nx), rng.uniform(0.1, 1, nx)
    box = Task(jnp.zeros((0, nx)), jnp.zeros(0), jnp.vstack([jnp.eye(nx), -jnp.eye(nx)]), jnp.concatenate([hi, -lo]))
    fn = HQP_JIT(lambda t, tgt: solve([box, Task(jnp.eye(nx), tgt, jnp.zeros((0, nx)), jnp.zeros(0))]))
    for _ in range(3):
        target = 2 * rng.normal(size=nx)
        r = fn(box, jnp.asarray(target, jnp.float32))
        np.testing.assert_allclose(np.asarray(r.x), np.clip(target, lo, hi), atol=2e-5)
        assert np.asarray(r.v[0]).max() <= 1e-5                # the box is never relaxed
        assert r.x.dtype == jnp.float32


def test_infeasible_box_gives_least_violation_no_nan():
    # x <= -1 and -x <= -1 (x >= 1): the least-violation point is 0 with both slacks 1.
    D = jnp.array([[1.0], [-1.0]])
    f = jnp.array([-1.0, -1.0])
    r = HQP_JIT(solve)([Task(jnp.zeros((0, 1)), jnp.zeros(0), D, f), Task(jnp.ones((1, 1)), jnp.array([5.0]), jnp.zeros((0, 1)), jnp.zeros(0))])
    assert np.all(np.isfinite(np.asarray(r.x)))
    np.testing.assert_allclose(np.asarray(r.x), [0.0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(r.v[0]), [1.0, 1.0], atol=1e-5)


def test_iteration_bound_reports_status_and_keeps_feasibility(padded):
    A, b, D, f, em, im = padded["small"][1]
    tasks = [Task(*[jnp.asarray(a[k]) for a in (A, b, D, f, em, im)]) for k in range(SMALL[0])]
    r = HQP_JIT(functools.partial(solve, max_iter=1))(tasks)
    assert int(r.status) == 1
    assert np.all(np.isfinite(np.asarray(r.x)))


def test_batch_stop_cuts_off_at_most_its_share(padded, results_f64):
    """Under vmap, ``batch_stop`` ends a level once at most floor(stop * batch) members are still
    iterating: per level at most that many are cut off (status 1), the members never cut off
    get exactly the full solve's answer, the levels above a member's first cut level keep their
    exact slacks, and the batch runs fewer iterations than to its slowest member."""
    B, stop = 40, 0.1
    allowed = int(np.floor(stop * B))
    exact = jax.tree_util.tree_map(lambda a: a[:B], results_f64["small"])
    fn = HQP_JIT(jax.vmap(lambda *a: solve([Task(*[x[k] for x in a]) for k in range(a[0].shape[0])],
                                           batch_stop=stop)))
    with x64():
        args = [np.stack([padded["small"][i][j] for i in range(B)]) for j in range(6)]
        r = jax.tree_util.tree_map(np.asarray, fn(*args))
    assert np.all(exact.level_status == 0)  # the full solve converges everywhere: cut-offs are the stop's
    cut = r.level_status == 1
    assert cut.any(), "the stop never acted: the test would not exercise it"
    assert np.all(cut.sum(axis=0) <= allowed)
    assert np.all(np.isfinite(r.x)) and not np.any(r.level_status == 2)
    never = ~cut.any(axis=1) & (r.status == 0)
    assert never.sum() >= B - SMALL[0] * allowed
    np.testing.assert_allclose(r.x[never], exact.x[never], rtol=1e-9, atol=1e-9)
    for i in np.nonzero(~never)[0]:
        first = int(np.argmax(cut[i])) if cut[i].any() else SMALL[0]
        for k in range(first):
            for a, e in ((r.w[k][i], exact.w[k][i]), (r.v[k][i], exact.v[k][i])):
                assert abs(np.linalg.norm(a) - np.linalg.norm(e)) <= 1e-6 * (1 + np.linalg.norm(e)), (i, k)
    # What the stop is for: the batch's loop lengths (its slowest member per level) are shorter.
    assert r.iterations.max(axis=0).sum() < exact.iterations.max(axis=0).sum()


def test_batch_stop_counts_only_the_fast_paths_refusals(padded, results_f64):
    """With the fast path, the active set runs on the problems it refused (gathered into a
    sub-batch padded with copies): ``batch_stop``'s fraction is of those problems, fillers and
    fast-answered ones not counted."""
    B, stop, n_ref = 40, 0.25, 7                           # compact 0.25: a sub-batch of 10, 3 fillers
    # The fast-path solve the other fast-path tests compiled (same chunks): who it refuses.
    refused = solve_batch(padded["small"][:160], "f64", fast=True).iterations.sum(axis=1) > 0
    with x64():
        args_all = [np.stack([padded["small"][i][j] for i in range(160)]) for j in range(6)]
        pick = np.concatenate([np.nonzero(refused)[0][:n_ref], np.nonzero(~refused)[0][:B - n_ref]])
        assert len(pick) == B and refused[pick].sum() == n_ref
        args = [a[pick] for a in args_all]
        fn = HQP_JIT(jax.vmap(lambda *a: solve([Task(*[x[k] for x in a]) for k in range(a[0].shape[0])],
                                               fast_path=True, compact=0.25, batch_stop=stop)))
        r = jax.tree_util.tree_map(np.asarray, fn(*args))
    exact_x = np.asarray(results_f64["small"].x)[pick]
    cut = r.level_status == 1
    assert cut.any()
    assert np.all(cut.sum(axis=0) <= int(np.floor(stop * n_ref)))
    ok = ~cut.any(axis=1)
    np.testing.assert_allclose(r.x[ok], exact_x[ok], rtol=1e-8, atol=1e-8)


def test_batch_stop_is_ignored_unbatched(padded, results_f64):
    one = HQP_JIT(lambda *a: solve([Task(*[x[k] for x in a]) for k in range(a[0].shape[0])], batch_stop=0.5))
    with x64():
        for i in range(3):
            r = jax.tree_util.tree_map(np.asarray, one(*[jnp.asarray(x) for x in padded["small"][i]]))
            np.testing.assert_allclose(r.x, results_f64["small"].x[i], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="batch_stop"):
        solve([Task(*[jnp.asarray(x[0]) for x in padded["small"][0]])], batch_stop=1.0)


def test_masked_rows_equal_removed_rows():
    rng = np.random.default_rng(5)
    nx = 7
    A, b = rng.normal(size=(5, nx)), rng.normal(size=5)
    D, f = rng.normal(size=(8, nx)), rng.normal(size=8)
    em = np.array([1, 0, 1, 1, 0], bool)
    im = np.array([1, 1, 0, 1, 0, 1, 1, 0], bool)
    t2 = Task(jnp.eye(nx), jnp.ones(nx), jnp.zeros((0, nx)), jnp.zeros(0))
    r1 = solve([Task(A, b, D, f, em, im), t2])
    r2 = solve([Task(A[em], b[em], D[im], f[im]), t2])
    np.testing.assert_allclose(np.asarray(r1.x), np.asarray(r2.x), atol=1e-4)
    assert np.all(np.asarray(r1.w[0])[~em] == 0) and np.all(np.asarray(r1.v[0])[~im] == 0)


# ----------------------------------------------------------------------------- unbatched factor reuse

_UNBATCHED = {}


def _unbatched_runs(probs, dtype, warm=None, reuse=True, fresh=False):
    """Each problem solved unbatched (``lax.map``: no vmap, so ``solve`` takes its unbatched build,
    which reuses a level's factorisation while the working set and hinge pattern are unchanged).
    ``reuse=False``: the batched build (refactorise every step) run unbatched, for comparison.
    One jitted function per (dtype, warm, reuse), shared by the tests; ``fresh``: trace anew
    (for a caller that patches what ``solve`` calls)."""
    from unittest import mock

    from wbcl_jax.hqp import cascade

    npdt = np.float64 if dtype == "f64" else np.float32
    args = [np.stack([p[j] for p in probs]) for j in range(6)]
    args = [a.astype(npdt) if a.dtype != bool else a for a in args]
    if warm is not None:
        args += [np.asarray(warm[0]), np.asarray(warm[1])]

    def one(a):
        if warm is None:
            return _one(*a)
        ws = HQPWarmStart(tuple(a[6][k] for k in range(a[6].shape[0])), tuple(a[7][k] for k in range(a[7].shape[0])))
        return _one(*a[:6], ws)

    patch = contextlib.nullcontext() if reuse else mock.patch.object(cascade, "_by_batching", lambda cu, cb: cb)
    ctx = x64() if dtype == "f64" else contextlib.nullcontext()
    key = (dtype, warm is not None, reuse)
    with ctx, patch:
        # traced under the patch on its first call; the patch is part of the key
        fn = None if fresh else _UNBATCHED.get(key)
        if fn is None:
            fn = HQP_JIT(lambda a: jax.lax.map(one, a))
            if not fresh:
                _UNBATCHED[key] = fn
        r = fn(args)
        return jax.tree_util.tree_map(np.asarray, r)


@pytest.mark.parametrize("dtype", ["f32"])
def test_unbatched_factor_reuse_equals_refactorising(padded, dtype):
    """The unbatched build (factor kept while the working set and hinge pattern stay the same)
    gives exactly what refactorising every step gives, cold and warm-started: the reused factor is
    the one that would be recomputed. In float32, the deployment follower's type ("f64" passes too,
    31 s of the suite's time; the reuse rule does not depend on the type)."""
    n = 60
    probs = padded["small"][:n]
    cold_r = _unbatched_runs(probs, dtype)
    cold_b = _unbatched_runs(probs, dtype, reuse=False)
    np.testing.assert_array_equal(cold_r.x, cold_b.x)
    np.testing.assert_array_equal(cold_r.iterations, cold_b.iterations)
    np.testing.assert_array_equal(cold_r.status, cold_b.status)
    # warm: every level jumps to the previous solution's working set (the jump's second try then
    # repeats the accepted set: the case the reuse is for)
    L = SMALL[0]
    wa = np.stack([np.stack([cold_r.active[k][i] for k in range(L)]) for i in range(n)])
    wv = np.stack([np.stack([cold_r.v[k][i] > 0 for k in range(L)]) for i in range(n)])
    warm_r = _unbatched_runs(probs, dtype, (wa, wv))
    warm_b = _unbatched_runs(probs, dtype, (wa, wv), reuse=False)
    np.testing.assert_array_equal(warm_r.x, warm_b.x)
    np.testing.assert_array_equal(warm_r.iterations, warm_b.iterations)
    assert np.all(np.isfinite(warm_r.x)) and np.all(np.isfinite(cold_r.x))


def test_unbatched_equals_batched_and_reuse_triggers(padded, results_f64):
    """The unbatched build agrees with the batched solve (the suite's reference results) on 60
    random hierarchies (the factor-reuse test's compiled runs), and it does skip factorisations: counted, fewer than Newton solves (on the
    follower's warm-started deployment problems about half are skipped, docs/hqp.md)."""
    from unittest import mock

    from wbcl_jax.hqp import active_set

    n = 60
    probs = padded["small"][:n]
    r = _unbatched_runs(probs, "f64")
    ref = results_f64["small"]
    scale = 1 + np.abs(ref.x[:n]).max(axis=1)
    assert np.max(np.abs(r.x - ref.x[:n]).max(axis=1) / scale) <= 1e-8
    np.testing.assert_array_equal(r.status, ref.status[:n])

    counts = {"factor": 0, "solve": 0}

    def counted(name, fn):
        def wrapped(*a, **k):
            jax.debug.callback(lambda: counts.__setitem__(name, counts[name] + 1))
            return fn(*a, **k)
        return wrapped

    with mock.patch.object(active_set, "eqp_factor", counted("factor", active_set.eqp_factor)), \
            mock.patch.object(active_set, "eqp_solve", counted("solve", active_set.eqp_solve)):
        _unbatched_runs(probs[:20], "f64", fresh=True)
        jax.effects_barrier()
    assert counts["solve"] > 0
    assert counts["factor"] < counts["solve"], counts   # cold random stacks: ~18 % skipped (242 of 295)


def test_block_rank_update_completes_what_the_gram_cannot_resolve():
    """float32: a row whose new component is 2e-3 of its norm is independent for Gram-Schmidt
    (tau = 1e-3) but below the Gram's eigenvalue test (max(tau^2, 100 eps) ~ 1.2e-5, a ratio of
    ~3.5e-3): the level falls back to Gram-Schmidt, unbatched and under vmap (where the batch
    decides once), and leaves Q orthonormal; a clearly dependent row stays out."""
    from wbcl_jax.hqp.linalg import append_rows, append_rows_block
    nx, m, tau = 8, 3, 1e-3
    rng = np.random.default_rng(5)
    base = rng.standard_normal((2, nx)).astype(np.float32)
    extra = base[0] + 2e-3 * np.linalg.norm(base[0]) * np.eye(nx, dtype=np.float32)[7]
    dep = (base[0] + base[1]).astype(np.float32)
    rows_ind = np.stack([base[0], base[1], extra])
    rows_dep = np.stack([base[0], base[1], dep])
    Q0 = jnp.zeros((nx, nx + m), jnp.float32)
    r0 = jnp.zeros((), jnp.int32)
    mask = jnp.ones(m, bool)
    blk = HQP_JIT(lambda rows: append_rows_block(Q0, r0, rows, mask, tau))
    gs = HQP_JIT(lambda rows: append_rows(jnp.zeros((nx, nx), jnp.float32), r0, rows, mask, tau)[:2])
    for rows, want in ((rows_ind, 3), (rows_dep, 2)):
        Q, rank = blk(jnp.asarray(rows))
        assert int(rank) == want == int(gs(jnp.asarray(rows))[1])
        Qk = np.asarray(Q)[:, :want]
        np.testing.assert_allclose(Qk.T @ Qk, np.eye(want), atol=2e-5)
        assert np.all(np.asarray(Q)[:, want:] == 0)
        # every row lies in span(Q)
        res = rows - (rows @ Qk) @ Qk.T
        assert np.max(np.linalg.norm(res, axis=1) / np.linalg.norm(rows, axis=1)) < 1e-4
    Qb, rb = HQP_JIT(jax.vmap(lambda rows: append_rows_block(Q0, r0, rows, mask, tau)))(
        jnp.asarray(np.stack([rows_ind, rows_dep])))
    assert np.asarray(rb).tolist() == [3, 2]


def test_working_set_hash_is_a_set_hash():
    from wbcl_jax.hqp.active_set import _set_hash
    h = lambda s: int(_set_hash(jnp.asarray(s, jnp.int32)))
    assert h([3, 7, -1, 12]) == h([12, -1, 7, 3]) == h([-1, 12, 3, 7])   # order and empty slots do not matter
    keys = {h([3, 7, -1, 12]), h([3, 7, -1, -1]), h([3, 8, -1, 12]), h([-1, -1, -1, -1]), h([0, -1, -1, -1])}
    assert len(keys) == 5                                                # other sets, other keys
    assert 0 not in keys                                                 # 0 marks an unused memory entry


def test_warm_started_follower_batches_do_not_cycle():
    """Warm-started float32 batches of the follower-sized benchmark problem (benchmarks/bench_hqp.py:
    60 variables, 4 levels, the next control step from the previous one's working sets). At
    degenerate vertices the rounded multipliers' signs made a level's working set cycle through
    zero-length steps (add row a, drop row b, add b, drop a, ...) until the iteration bound
    (on the dev CPU 5 of these 256 members ran 195-384 iterations; the other members'
    answers are unchanged by the cycle check). A working set repeated at the same x now ends the
    level there (status 1), so no level reaches its bound of 3 nx + 10."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_hqp import as_float32, follower_problem, make_solver, perturb, stack

    jit_ns = types.SimpleNamespace(jit=HQP_JIT, vmap=jax.vmap)

    cold, warm = make_solver(jit_ns, False), make_solver(jit_ns, True)    # the benchmark's own batched solves
    cap = 3 * 60 + 10
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        prev = [follower_problem(rng) for _ in range(128)]
        nxt = [perturb(p, rng) for p in prev]
        r = jax.tree_util.tree_map(np.asarray, warm(as_float32(stack(nxt)), cold(as_float32(stack(prev))).warm))
        assert np.all(np.isfinite(r.x)) and not np.any(r.status == 2)
        assert r.iterations.max() < cap and r.final_iterations.max() < cap, (seed, r.iterations.max(axis=0))


def test_warm_start_carries_only_needed_rows():
    # Level 0: the box x <= 1 (two rows). Level 1: x0 = 1 (met on its bound: a zero multiplier if
    # held) and x1 = 3 (cut to 1 by its row: a positive multiplier). A warm start holding both rows
    # jumps to the optimum, where row 0 stays held at its zero multiplier; only row 1 is passed on
    # (carried along, a zero-multiplier row is forced tight by every following jump: at 500 Hz such
    # rows accumulated and cost the deployment follower a capped tie-break level in 21 % of ticks,
    # docs/hqp.md). A level stopped by its iteration bound passes on nothing (a mid-way set).
    nx = 2
    box = Task(jnp.zeros((0, nx)), jnp.zeros(0), jnp.eye(nx), jnp.ones(nx))
    track = Task(jnp.eye(nx), jnp.array([1.0, 3.0]), jnp.zeros((0, nx)), jnp.zeros(0))
    held = np.zeros((3, 4), bool)
    held[1, :2] = True                                     # level 1 holds both box rows
    for dt in (jnp.float64, jnp.float32):
        tasks = [jax.tree_util.tree_map(lambda a: a.astype(dt), t) for t in (box, track)]
        warm = HQPWarmStart((jnp.zeros(2, bool), jnp.zeros(0, bool)), (jnp.zeros(2, bool), jnp.zeros(0, bool)),
                            jnp.asarray(held))
        for ws in (None, warm):
            r = HQP_JIT(solve)(tasks, warm_start=ws)
            np.testing.assert_allclose(np.asarray(r.x), [1.0, 1.0], atol=1e-5)
            assert int(r.status) == 0
            w = np.asarray(r.warm.working)                 # (L + 1, L * mi), mi = 2
            assert w[1].tolist() == [False, True, False, False], (ws is None, w[1])
        capped = HQP_JIT(functools.partial(solve, max_iter=1))(tasks)
        lst = np.asarray(capped.level_status)
        assert (lst == 1).any()
        assert not np.asarray(capped.warm.working)[np.r_[lst != 0, True]].any()


def test_iteration_budget_bounds_the_solve_in_priority_order(padded, results_f64):
    # iter_budget caps the active-set iterations of the whole solve (levels in order, then the
    # minimum-norm level). Where the unbudgeted solve needs no more, the answer is the same; where
    # it needs more, status 1, and every level that finished within the budget is unchanged.
    B, n = 12, 40
    probs = padded["small"][:n]
    ref = jax.tree_util.tree_map(lambda a: a[:n], results_f64["small"])
    ref_total = ref.iterations.sum(1) + ref.final_iterations

    def one(A, b, D, f, em, im):
        tasks = [Task(A[k], b[k], D[k], f[k], em[k], im[k]) for k in range(A.shape[0])]
        return solve(tasks, iter_budget=B)

    with x64():
        args = [np.stack([p[j] for p in probs]) for j in range(6)]
        r = jax.tree_util.tree_map(np.asarray, HQP_JIT(jax.vmap(one))(*args))
        # Unbatched (the deployment tick's build, with factorisation reuse).
        i_in, i_cut = int(np.argmax(ref_total <= B)), int(np.argmax(ref_total > B))
        u_in, u_cut = (jax.tree_util.tree_map(np.asarray, HQP_JIT(one)(*[a[i] for a in args])) for i in (i_in, i_cut))
    total = r.iterations.sum(1) + r.final_iterations
    assert total.max() <= B
    assert (ref_total > B).any() and (ref_total <= B).any()      # both cases are exercised
    within = ref_total <= B
    np.testing.assert_allclose(r.x[within], ref.x[within], atol=1e-10)
    assert np.all(r.status[~within] == 1)
    assert np.all(np.isfinite(r.x))
    for i in np.nonzero(~within)[0]:
        # Levels finished before the budget ran out (their own count below what was left) keep
        # the unbudgeted slacks: priority order is kept.
        left = B
        for k in range(r.iterations.shape[1]):
            if ref.iterations[i, k] >= left:
                break
            for got, want in ((r.w[k], ref.w[k]), (r.v[k], ref.v[k])):
                np.testing.assert_allclose(got[i], want[i], atol=1e-8)
            left -= ref.iterations[i, k]
    np.testing.assert_allclose(u_in.x, ref.x[i_in], atol=1e-8)
    assert u_cut.iterations.sum() + u_cut.final_iterations <= B and int(u_cut.status) == 1
    assert np.all(np.isfinite(u_cut.x))
