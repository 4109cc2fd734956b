"""CPU oracle for the HQP tests (test-only): float64 level-by-level slack freezing with DAQP.

Level k is solved over y = (z, v) with x = x0 + Z z, Z an orthonormal basis (SVD, numpy) of the
null space of all higher equality rows, so those rows keep their optimal residuals exactly:

    minimise |A (x0 + Z z) - b|^2 + |v|^2
    s.t.     D (x0 + Z z) - f <= v,     G (x0 + Z z) <= h + margin

where G, h are the higher inequalities relaxed by their frozen optimal slacks. DAQP (a dual
active-set solver) with its automatic proximal regularisation handles the semi-definite z block.
An optional last level minimises |x|^2 over the optimal set, as the JAX solver does.
"""

from __future__ import annotations

import numpy as np
import daqp
import clarabel
import scipy.sparse as sp

MARGIN = 1e-10


def _null_basis(M, Z, rtol=1e-9):
    if M.shape[0] == 0 or Z.shape[1] == 0:
        return Z
    MZ = M @ Z
    u, s, vt = np.linalg.svd(MZ, full_matrices=True)
    scale = max(1.0, np.linalg.norm(M, axis=1).max()) if M.size else 1.0
    r = int(np.sum(s > rtol * scale))
    return Z @ vt[r:].T


def _qp(H, c, C, u):
    """min 1/2 y'Hy + c'y s.t. C y <= u, with DAQP."""
    H = np.ascontiguousarray(H, float)
    if C.shape[0] == 0:
        # Unconstrained (PSD): least-squares minimiser.
        return -np.linalg.lstsq(H, c, rcond=None)[0]
    C = np.ascontiguousarray(C, float)
    u = np.ascontiguousarray(u, float)
    lo = np.full_like(u, -1e30)
    sense = np.zeros(len(u), dtype=np.int32)
    # DAQP's dual method needs a definite Hessian: proximal-point iterations (the centre moves to
    # the last solution) make it definite without biasing the optimum.
    rho = 1e-9 * (1.0 + np.trace(H) / len(H))
    Hr = H + rho * np.eye(len(H))
    y = np.zeros(len(H))
    for _ in range(30):
        y_new, fval, flag, info = daqp.solve(Hr, np.ascontiguousarray(c - rho * y, float), C, u, lo, sense,
                                             primal_tol=1e-12, dual_tol=1e-12, iter_limit=100000, eps_prox=0)
        if flag < 1:
            break
        y_new = np.asarray(y_new)
        done = np.linalg.norm(y_new - y) <= 1e-13 * (1.0 + np.linalg.norm(y_new))
        y = y_new
        if done:
            break
    if flag < 1:
        # DAQP can report cycling on heavily degenerate sets (duplicated rows); fall back to an
        # interior-point solve, which degeneracy does not disturb.
        y = _clarabel(H, c, C, u)
    return np.asarray(y)
    return np.asarray(y)


def _clarabel(H, c, C, u):
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-11
    st.max_iter = 500
    s = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), np.asarray(c, float), sp.csc_matrix(C),
                               np.asarray(u, float), [clarabel.NonnegativeConeT(len(u))], st)
    sol = s.solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        raise RuntimeError(f"reference QP failed: daqp and clarabel ({sol.status})")
    return np.asarray(sol.x)


def _hard_bound(G, h, x):
    """Right-hand side of the frozen rows for a step from x: never below the current value, so a
    solver's own feasibility tolerance on an earlier level cannot make a later one infeasible."""
    return np.maximum(h - G @ x, 0.0) + MARGIN * (1 + np.abs(h))


def _merge_hard(G, h, D, hD):
    """Append frozen rows; drop zero rows (always met) and keep one copy of duplicated rows
    (with the tightest bound): duplicates make DAQP's active set cycle."""
    G = np.vstack([G, D])
    h = np.concatenate([h, hD])
    nz = np.linalg.norm(G, axis=1) > 0
    G, h = G[nz], h[nz]
    _, first, inv = np.unique(G, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    hmin = np.full(len(first), np.inf)
    np.minimum.at(hmin, inv, h)
    return G[first], hmin


def reference_solve(levels, min_norm=True):
    """``levels``: list of (A, b, D, f) float64 arrays with masked rows already removed.
    Returns dict(x, w=[...], v=[...])."""
    nx = (levels[0][0].shape[1])
    x = np.zeros(nx)
    Z = np.eye(nx)
    G = np.zeros((0, nx))
    h = np.zeros(0)
    for A, b, D, f in levels:
        nz, m = Z.shape[1], D.shape[0]
        AZ, DZ, GZ = A @ Z, D @ Z, G @ Z
        r0 = A @ x - b
        if nz > 0:
            H = np.zeros((nz + m, nz + m))
            H[:nz, :nz] = AZ.T @ AZ
            H[nz:, nz:] = np.eye(m)
            c = np.concatenate([AZ.T @ r0, np.zeros(m)])
            C = np.block([[DZ, -np.eye(m)], [GZ, np.zeros((G.shape[0], m))]])
            u = np.concatenate([f - D @ x, _hard_bound(G, h, x)])
            y = _qp(H, c, C, u)
            x = x + Z @ y[:nz]
        G, h = _merge_hard(G, h, D, np.maximum(f, D @ x))
        Z = _null_basis(A, Z)
    if min_norm and Z.shape[1] > 0:
        GZ = G @ Z
        y = _qp(Z.T @ Z, Z.T @ x, GZ, _hard_bound(G, h, x))
        x = x + Z @ y
    w = [A @ x - b for A, b, D, f in levels]
    v = [np.maximum(D @ x - f, 0.0) for A, b, D, f in levels]
    return dict(x=x, w=w, v=v)
