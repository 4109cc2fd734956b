"""The cascade: levels solved in priority order, each in the null space of the equalities above
and under the inequalities above relaxed by their frozen optimal slacks; then a minimum-norm
level that fixes whatever freedom is left."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from .active_set import STATUS_MAX_ITER, STATUS_OK, LevelParams, solve_level
from .fast import equality_cascade, guessed_cascade
from .linalg import append_rows, append_rows_block, broadcast_unbatched
from .task import Task


class HQPWarmStart(NamedTuple):
    """What a previous solve learnt, per level (shapes of that level's inequality rows):
    ``active``: rows in the final working set; ``violated``: rows with a positive slack;
    ``working`` (optional, (L + 1, L * mi) bool, mi = the largest level's inequality count):
    the hard rows each level ended holding with a clearly positive multiplier (none for a level
    stopped early; ``HQPResult.warm``), and the minimum-norm level's final working set.

    ``working`` is what makes a warm start pay: the final working set loses every row that a
    lower level's equalities imply (a full-rank stack ends with none), while the per-level sets
    are exactly what each level needs to jump to its optimum. ``empty_warm_start`` gives the
    all-false value of the right shapes (to initialise a carry)."""

    active: Tuple[jnp.ndarray, ...]
    violated: Tuple[jnp.ndarray, ...]
    working: Optional[jnp.ndarray] = None


def empty_warm_start(nin: Sequence[int]) -> HQPWarmStart:
    """All-false warm start for a stack whose levels have ``nin[k]`` inequality rows; same pytree
    structure as ``HQPResult.warm``, so it can initialise an env state or a scan carry."""
    nin = [int(n) for n in nin]
    L, mi = len(nin), max(1, max(nin, default=0))
    act = tuple(jnp.zeros(n, bool) for n in nin)
    return HQPWarmStart(act, act, jnp.zeros((L + 1, L * mi), bool))


class HQPResult(NamedTuple):
    """``x`` (nx,). Per level k: ``w[k]`` = A_k x - b_k (neq_k,), ``v[k]`` = max(0, D_k x - f_k)
    (nin_k,), both zero on masked rows, evaluated at the returned x; ``active[k]`` (nin_k,) bool:
    level k's own inequality rows in the final working set (held at their relaxed bound).
    ``iterations`` (L,) active-set iterations per level, ``final_iterations`` those of the
    minimum-norm level; ``status``: 0 ok, 1 an iteration bound was hit (x is the best feasible
    iterate), 2 numerical fallback (a factorisation failed; x is the last good iterate);
    ``level_status`` (L,); ``rank``: rank of all equality rows held."""

    x: jnp.ndarray
    w: Tuple[jnp.ndarray, ...]
    v: Tuple[jnp.ndarray, ...]
    active: Tuple[jnp.ndarray, ...]
    iterations: jnp.ndarray
    final_iterations: jnp.ndarray
    status: jnp.ndarray
    level_status: jnp.ndarray
    rank: jnp.ndarray
    # (L + 1, L * mi) bool: per level, the rows it ended holding with a clearly positive multiplier;
    # the last row, the minimum-norm level's whole final working set (``active``; see HQPWarmStart)
    working: jnp.ndarray

    @property
    def warm(self) -> HQPWarmStart:
        """The warm start for the next solve of a similar stack (carry it in an env state).

        A level that stopped short of its optimum (an iteration bound or a cycle, status != 0)
        passes on no working set: its set is a mid-way one, and a jump to it was accepted (it is
        feasible and lowers the objective) only to be unwound a row at a time, so at 500 Hz one
        capped tick made the next ones capped too (docs/hqp.md)."""
        ok = jnp.concatenate([self.level_status == STATUS_OK, (self.status == STATUS_OK)[..., None]], axis=-1)
        return HQPWarmStart(tuple(self.active), tuple(vk > 0 for vk in self.v), self.working & ok[..., None])


# The vmap axis of the batched solver copy (``_by_batching``, ``_fast_or_full``): ``batch_stop``
# counts the members still iterating over it.
BATCH_AXIS = "hqp_batch"


def default_params(dtype, nx: int, max_iter=None, tol=None, reg=None, rank_tol=None):
    """Tolerances by precision. float64: close to the exact lexicographic optimum; float32: the
    proximal weight must stay well above rounding (normal equations square the condition)."""
    f64 = jnp.dtype(dtype) == jnp.float64
    d = dict(tol=1e-9, reg=1e-12, dep=1e-9, lam=1e-9, rank=1e-9, perturb=1e-11) if f64 else \
        dict(tol=1e-4, reg=1e-6, dep=1e-4, lam=1e-4, rank=1e-3, perturb=1e-6)
    p = LevelParams(
        perturb=d["perturb"],
        max_iter=int(max_iter if max_iter is not None else 3 * nx + 10),
        tol=float(tol if tol is not None else d["tol"]),
        reg=float(reg if reg is not None else d["reg"]),
        dep_tol=d["dep"],
        lam_tol=d["lam"],
    )
    return p, float(rank_tol if rank_tol is not None else d["rank"])


def _pad_rows(M, rows):
    return jnp.pad(M, [(0, rows - M.shape[0])] + [(0, 0)] * (M.ndim - 1))


def _warm_masks(warm_start, tasks, mi):
    """Accept an HQPWarmStart, an HQPResult, or a bare tuple of per-level active masks."""
    if warm_start is None:
        return None
    if isinstance(warm_start, HQPResult):
        warm_start = warm_start.warm
    working = None
    if isinstance(warm_start, HQPWarmStart):
        act, vio, working = warm_start.active, warm_start.violated, warm_start.working
    else:
        act, vio = tuple(warm_start), tuple(jnp.zeros(t.nin, bool) for t in tasks)
    if len(act) != len(tasks) or len(vio) != len(tasks):
        raise ValueError(f"warm start has {len(act)} levels, the stack {len(tasks)}")
    wa = jnp.stack([_pad_rows(jnp.asarray(a, bool), mi) for a in act])
    wv = jnp.stack([_pad_rows(jnp.asarray(v, bool), mi) for v in vio])
    L = len(tasks)
    if working is None:
        # Old-style warm start: every level tries the final working set.
        working = jnp.broadcast_to(wa.reshape(-1), (L + 1, L * mi))
    working = jnp.asarray(working, bool)
    if working.shape != (L + 1, L * mi):
        raise ValueError(f"warm start 'working' has shape {working.shape}, expected {(L + 1, L * mi)}")
    return wa, wv, working


def solve(tasks: Sequence[Task], warm_start=None, *, max_iter: Optional[int] = None,
          tol: Optional[float] = None, reg: Optional[float] = None, rank_tol: Optional[float] = None,
          min_norm: bool = True, fast_path: bool = False, compact=0.25,
          fast_iters: int = 0, block_rank: Optional[bool] = None, batch_stop: float = 0.0,
          iter_budget: Optional[int] = None) -> HQPResult:
    """Solve the hierarchy ``tasks`` (highest priority first). Pure; shapes fixed at trace time;
    works under ``jit``/``vmap``; the dtype follows the inputs.

    ``max_iter``: active-set iterations per level (default 3 nx + 10); ``tol``: stationarity
    tolerance (relative, in units of the slack norm); ``reg``: proximal weight relative to each
    level's scale; ``rank_tol``: relative threshold for dependent equality rows; ``min_norm``:
    finish with the minimum-norm x over the optimal set (otherwise x is the last level's iterate,
    which depends on the path); ``fast_path``: first try the closed-form equality cascade, exact
    when no inequality binds and checked (``fast.py``); the full solver runs only when the check
    fails (per problem unbatched, per batch under ``vmap``). Needs ``min_norm``. ``compact`` (a
    fraction or a tuple of them): under ``vmap``, if at most that fraction of the batch needs the
    full solver, it runs on those alone, gathered into a sub-batch of that size (the smallest
    that fits). ``fast_iters``: where the equality cascade's check fails, try that many
    primal-dual active-set steps per level with their KKT check (``fast.guessed_cascade``, exact
    where it answers, binding rows included) before the active-set cascade; 0: skip.
    ``block_rank``: add each level's equality rows to the held basis as one block
    (``linalg.append_rows_block``: one ``eigh``, fewer sequential kernels) instead of row by row
    by Gram-Schmidt; None: the block off the CPU (where it measured slower, docs/hqp.md), on
    elsewhere, decided by ``jax.default_backend()`` at trace time. ``batch_stop``: under ``vmap``,
    end each level's active-set loop once at most this fraction of the batch is still iterating
    (instead of when the slowest member is done); the members cut off keep their current
    iterate, feasible for the hard rows, with status 1 as at ``max_iter``. 0 (default): exact;
    unbatched solves ignore it. A cost knob for training batches, where a level's time on the
    GPU is its slowest member's iteration count (docs/hqp.md). ``iter_budget``: at most this many
    active-set iterations in the whole solve (all levels and the minimum-norm level, in priority
    order; each level still at most ``max_iter``): a bound on a real-time tick. A level reached
    with the budget spent is skipped (x unchanged, status 1); a level that spends it mid-way keeps
    its current iterate (status 1); the levels above are solved as without the budget, so the hard
    rows still hold. None: no budget.
    """
    tasks = list(tasks)
    if not tasks:
        raise ValueError("solve() needs at least one task")
    L = len(tasks)
    nx = tasks[0].A.shape[-1]
    dtype = jnp.result_type(*[t.A for t in tasks], *[t.b for t in tasks], *[t.D for t in tasks], *[t.f for t in tasks])
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    params, rank_tol = default_params(dtype, nx, max_iter, tol, reg, rank_tol)
    if block_rank is None:
        block_rank = jax.default_backend() != "cpu"
    block_rank = bool(block_rank)
    me = max(1, max(t.neq for t in tasks))
    mi = max(1, max(t.nin for t in tasks))

    # Pad every level to the same shapes so one scan body (compiled once) serves all levels.
    As, bs, ems, Ds, fs, ims = [], [], [], [], [], []
    for t in tasks:
        em, im = t.masks()
        A = jnp.asarray(t.A, dtype) * em[:, None]
        D = jnp.asarray(t.D, dtype) * im[:, None]
        As.append(_pad_rows(A, me)); bs.append(_pad_rows(jnp.asarray(t.b, dtype) * em, me))
        ems.append(_pad_rows(em, me))
        Ds.append(_pad_rows(D, mi)); fs.append(_pad_rows(jnp.asarray(t.f, dtype) * im, mi))
        ims.append(_pad_rows(im, mi))
    A, b, em, D, f, im = map(jnp.stack, (As, bs, ems, Ds, fs, ims))
    warm = _warm_masks(warm_start, tasks, mi)
    if warm is None:
        wa = wv = jnp.zeros((L, mi), bool)
        wr = jnp.zeros((L + 1, L * mi), bool)
    else:
        wa, wv, wr = warm
    # Two builds of the same solver: unbatched, each level keeps its last factorisation while the
    # working set and hinge pattern stay the same (lax.cond, exact); batched (under vmap a cond
    # runs both branches) it refactorises every step, as before. ``_by_batching`` picks per call.
    batch_stop = float(batch_stop)
    if not 0.0 <= batch_stop < 1.0:
        raise ValueError(f"batch_stop must be in [0, 1), got {batch_stop}")
    params_b = params._replace(batch_axis=BATCH_AXIS, batch_stop=batch_stop) if batch_stop > 0 else params
    if iter_budget is not None and (isinstance(iter_budget, bool) or int(iter_budget) != iter_budget
                                    or iter_budget < 1):
        raise ValueError(f"iter_budget must be an integer >= 1 or None, got {iter_budget!r}")
    budget = None if iter_budget is None else int(iter_budget)
    core_b = functools.partial(_solve_padded, params=params_b, rank_tol=rank_tol, min_norm=min_norm,
                               has_warm=warm is not None, block_rank=block_rank, budget=budget)
    core_u = functools.partial(_solve_padded, params=params._replace(reuse=True), rank_tol=rank_tol,
                               min_norm=min_norm, has_warm=warm is not None, block_rank=block_rank,
                               budget=budget)
    args = (A, b, em, D, f, im, wa, wv, wr)
    if fast_path and min_norm:
        solver = _fast_or_full(core_u, core_b, rank_tol, tuple(t.neq for t in tasks), compact,
                               params, int(fast_iters))
    else:
        solver = _by_batching(core_u, core_b)
    x, iters, final_it, status, lstat, rank, working = solver(*args)

    active_all = working[L].reshape(L, mi)
    w, v, act = [], [], []
    for k, t in enumerate(tasks):
        w.append((A[k] @ x - b[k])[: t.neq] * em[k][: t.neq])
        v.append((jnp.maximum(D[k] @ x - f[k], 0.0) * im[k])[: t.nin])
        act.append(active_all[k][: t.nin])
    return HQPResult(x, tuple(w), tuple(v), tuple(act), iters, final_it, status, lstat, rank, working)


def _by_batching(core_u, core_b):
    """``core_u`` when called unbatched, ``jax.vmap(core_b)`` under ``vmap`` (a custom batching
    rule): the two compute the same function, ``core_u`` with ``lax.cond`` shortcuts that pay
    only where cond runs one branch."""

    @jax.custom_batching.custom_vmap
    def run(*args):
        return core_u(*args)

    @run.def_vmap
    def _rule(axis_size, in_batched, *args):
        # Unbatched arguments stay unbatched (in_axes None): the same program plain vmap gave.
        out = jax.vmap(core_b, in_axes=tuple(0 if bt else None for bt in in_batched), axis_size=axis_size,
                       axis_name=BATCH_AXIS)(*args)
        return out, tuple(True for _ in out)

    return run


def _fast_or_full(core_u, core_b, rank_tol, neqs, compact, params=None, fast_iters=0):
    """``core``'s signature and outputs (``core_u`` unbatched, ``core_b`` under ``vmap``, see
    ``_by_batching``), trying the checked equality cascade (``fast.py``) first.

    Unbatched, ``lax.cond`` runs only the branch taken: the full active-set solve costs nothing
    when the fast answer passes its checks. Under ``vmap`` a batched predicate would turn the
    cond into a select that runs both branches for everyone; the custom batching rule instead
    decides once per batch: every problem fast -> done; at most ``compact`` of the batch refused
    -> the full solver runs on those alone, gathered into a fixed-size sub-batch (the batched
    factorisations then work on fewer matrices); more -> on the whole batch. Each problem keeps the
    fast answer where its own check passed: the same answer a per-problem loop gives."""

    def fast(A, b, em, D, f, im, wa, wv, wr):
        x, ok, rank = equality_cascade(A, b, D, f, im, rank_tol, neqs)
        shapes = jax.eval_shape(core_u, A, b, em, D, f, im, wa, wv, wr)
        zeros = [jnp.zeros(s.shape, s.dtype) for s in shapes]
        zeros[0] = x.astype(shapes[0].dtype)
        zeros[5] = rank.astype(shapes[5].dtype)
        return tuple(zeros), ok

    def guessed(A, b, em, D, f, im, wa, wv, wr):
        x, ok, rank, working, _ = guessed_cascade(A, b, D, f, im, rank_tol, params, fast_iters,
                                                  (wr, wv), neqs)
        shapes = jax.eval_shape(core_u, A, b, em, D, f, im, wa, wv, wr)
        out = [jnp.zeros(s.shape, s.dtype) for s in shapes]
        out[0] = x.astype(shapes[0].dtype)
        out[5] = rank.astype(shapes[5].dtype)
        out[6] = working.astype(shapes[6].dtype)
        return tuple(out), ok

    def pick(ok, a, b):
        return tuple(jnp.where(ok.reshape(ok.shape + (1,) * (r.ndim - ok.ndim)), r, c) for r, c in zip(a, b))

    @jax.custom_batching.custom_vmap
    def fast_or_full(A, b, em, D, f, im, wa, wv, wr):
        args = (A, b, em, D, f, im, wa, wv, wr)
        res, ok = fast(*args)
        if fast_iters:
            def second():
                res2, ok2 = guessed(*args)
                return jax.lax.cond(ok2, lambda: res2, lambda: core_u(*args))
            return jax.lax.cond(ok, lambda: res, second)
        return jax.lax.cond(ok, lambda: res, lambda: core_u(*args))

    @fast_or_full.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = broadcast_unbatched(axis_size, in_batched, args)
        res, ok = jax.vmap(fast)(*args)
        if fast_iters:
            def with_guess():
                res2, ok2 = jax.vmap(guessed)(*args)
                return pick(ok, res, res2), ok | ok2
            res, ok = jax.lax.cond(jnp.all(ok), lambda: (res, ok), with_guess)

        def with_full():
            # batch_stop counts the problems whose answer is used: those the fast path refused.
            full = jax.vmap(core_b, axis_name=BATCH_AXIS)(*args, ~ok)
            pick = lambda r, c: jnp.where(ok.reshape((-1,) + (1,) * (r.ndim - 1)), r, c)  # noqa: E731
            return tuple(pick(r, c) for r, c in zip(res, full))

        # Sub-batch sizes, smallest first; the smallest that holds every refused problem is used.
        fracs = (compact,) if isinstance(compact, (int, float)) else tuple(compact)
        Ks = sorted({K for K in (int(math.ceil(axis_size * fr)) for fr in fracs) if 0 < K < axis_size})
        n_bad = jnp.sum(~ok)

        def compacted(K):
            def run():
                # Fill with a refused problem: duplicates solve the same inputs, write the same values.
                idx = jnp.nonzero(~ok, size=K, fill_value=jnp.argmax(~ok))[0]
                real = jnp.arange(K) < n_bad                # the fillers do not count for batch_stop
                full = jax.vmap(core_b, axis_name=BATCH_AXIS)(*[a[idx] for a in args], real)
                return tuple(r.at[idx].set(c) for r, c in zip(res, full))
            return run

        # 0: all fast; 1..len(Ks): the smallest sub-batch that holds them; len(Ks) + 1: whole batch.
        tier = jnp.sum(n_bad > jnp.asarray(Ks, jnp.int32)) if Ks else 0
        branch = jnp.where(n_bad == 0, 0, 1 + tier)
        out = jax.lax.switch(branch, [lambda: res] + [compacted(K) for K in Ks] + [with_full])
        return out, tuple(True for _ in out)

    return fast_or_full


def _solve_padded(A, b, em, D, f, im, wa, wv, wr, weight=None, *, params, rank_tol, min_norm, has_warm,
                  block_rank=False, budget=None):
    """The active-set cascade on the padded stack; returns
    ``(x, iterations, final_iterations, status, level_status, rank, working)``. ``weight``: see
    ``active_set.solve_level`` (batched copies with ``batch_stop`` only). ``budget``: the solve's
    iteration budget (None: none), spent level by level in priority order."""
    L, mi, nx = D.shape
    dtype = A.dtype
    dn = jnp.linalg.norm(D, axis=-1)                       # (L, mi)
    hard_ok = im & (dn > 0)                                # a zero row 0 <= f + v is always met once frozen
    G = (D / jnp.where(dn > 0, dn, 1.0)[..., None]).reshape(L * mi, nx)
    warm = (wa, wv, wr) if has_warm else None
    ns = nx                                                # at most nx independent active rows
    def level(carry, xs):
        if budget is None:
            return run_level(carry, xs)
        # Budget spent: the level is skipped whole (x unchanged, status 1); its jump, Gram-Schmidt
        # and checks are most of a level's cost on the CPU, where cond runs one branch.
        skipped = (jnp.zeros((), jnp.int32), jnp.asarray(STATUS_MAX_ITER, jnp.int32), jnp.zeros(L * mi, bool))
        return jax.lax.cond(carry[-1] > 0, run_level, lambda c, _: (c, skipped), carry, xs)

    def run_level(carry, xs):
        x, Q, rank, h, hmask, slots, left = carry
        k, Ak, bk, emk, Dk, fk, imk, hok, dnk, wrk, wvk = xs
        N = jnp.eye(nx, dtype=dtype) - Q @ Q.T
        lw = None
        if warm is not None:
            rows = wrk & hmask
            lw = (jnp.nonzero(rows, size=ns, fill_value=-1)[0].astype(jnp.int32), wvk & imk)
        x, slots, it, st, strong = solve_level(x, N, G, h, hmask, slots, Ak, bk, Dk, fk, params, lw, weight,
                                               None if budget is None else left)
        ws = _slot_mask(jnp.where(strong, slots, -1), L * mi)
        # Freeze: this level's rows become hard, relaxed by their optimal slacks.
        vk = jnp.maximum(Dk @ x - fk, 0.0)
        hk = (fk + vk) / jnp.where(dnk > 0, dnk, 1.0)
        # Anti-degeneracy: relax each frozen bound by a tiny, row-dependent amount (far below the
        # tolerances), so that a vertex where more rows are tight than there are free directions
        # (duplicated rows, several levels' slacks frozen at one point) splits into nearby regular
        # vertices instead of making the active set cycle through zero-length steps.
        jitter = 0.5 + jnp.mod(0.6180339887 * (k * mi + jnp.arange(mi) + 1.0), 1.0)
        hk = jnp.where(hok, hk + params.perturb * (1.0 + jnp.abs(hk)) * jitter.astype(dtype), 0.0)
        h = jax.lax.dynamic_update_slice(h, hk, (k * mi,))
        hmask = jax.lax.dynamic_update_slice(hmask, hok, (k * mi,))
        rank_before = rank
        if block_rank:
            Q, rank = append_rows_block(Q, rank, Ak, emk, rank_tol)
        else:
            Q, rank, _ = append_rows(Q, rank, Ak, emk, rank_tol)
        # A working-set row may now be implied by the new equalities: drop it (it stays tight).
        # Without new equality rows the slots stay independent: the check is skipped.
        keep = _independent_slots(Q, rank, G, slots, rank_tol, rank > rank_before)
        slots = jnp.where(keep, slots, -1)
        return (x, Q, rank, h, hmask, slots, left - it), (it, st, ws)

    x0 = jnp.zeros(nx, dtype)
    # Block update: Q gets nx + me columns, so a level's block of me new columns always fits.
    Q0 = jnp.zeros((nx, nx + (A.shape[1] if block_rank else 0)), dtype)
    carry = (x0, Q0, jnp.zeros((), jnp.int32), jnp.zeros(L * mi, dtype),
             jnp.zeros(L * mi, bool), jnp.full((ns,), -1, jnp.int32), jnp.asarray(budget or 0, jnp.int32))
    if warm is not None:
        _, wv_s, wr_s = warm
    else:
        wv_s, wr_s = jnp.zeros((L, mi), bool), jnp.zeros((L + 1, L * mi), bool)
    xs = (jnp.arange(L, dtype=jnp.int32), A, b, em, D, f, im, hard_ok, dn, wr_s[:L], wv_s)
    (x, Q, rank, h, hmask, slots, left), (iters, lstat, working) = jax.lax.scan(level, carry, xs)

    final_it = jnp.zeros((), jnp.int32)
    final_st = jnp.zeros((), jnp.int32)
    if min_norm:
        N = jnp.eye(nx, dtype=dtype) - Q @ Q.T
        lw = None
        if warm is not None:
            lw = (jnp.nonzero(wr_s[L] & hmask, size=ns, fill_value=-1)[0].astype(jnp.int32),
                  jnp.zeros(1, bool))
        I = jnp.eye(nx, dtype=dtype)
        zD = jnp.zeros((1, nx), dtype)
        p_final = params._replace(reg=0.0)                 # the identity objective is already strictly convex
        def final(x, slots):
            return solve_level(x, N, G, h, hmask, slots, I, jnp.zeros(nx, dtype), zD, jnp.zeros(1, dtype),
                               p_final, lw, weight, None if budget is None else left)[:4]

        if budget is None:
            x, slots, final_it, final_st = final(x, slots)
        else:
            x, slots, final_it, final_st = jax.lax.cond(
                left > 0, final, lambda x, slots: (x, slots, jnp.zeros((), jnp.int32),
                                                   jnp.asarray(STATUS_MAX_ITER, jnp.int32)), x, slots)

    working = jnp.concatenate([working, _slot_mask(slots, L * mi)[None]])
    status = jnp.maximum(jnp.max(lstat), final_st).astype(jnp.int32)
    return x, iters, final_it, status, lstat, rank, working


def _slot_mask(slots, m):
    return jnp.zeros(m, bool).at[jnp.maximum(slots, 0)].max(slots >= 0)


def _independent_slots(Q, rank, G, slots, tau, changed):
    rows = G[jnp.maximum(slots, 0)]
    occ = slots >= 0
    idx = jnp.arange(slots.shape[0], dtype=jnp.int32)
    upto = jnp.where(changed, jnp.max(jnp.where(occ, idx + 1, 0), initial=0), 0)
    _, _, kept = append_rows(Q, rank, rows, occ, tau, upto)
    return jnp.where(changed, kept, occ)
