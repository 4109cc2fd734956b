"""A prioritised task ``A x - b = w``, ``D x - f <= v`` with row masks (fixed shapes)."""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp


class Task(NamedTuple):
    """One priority level.

    ``A`` (neq, nx), ``b`` (neq,), ``D`` (nin, nx), ``f`` (nin,). ``eq_mask`` (neq,) and
    ``ineq_mask`` (nin,) switch rows off without changing shapes (a swing foot, a disabled
    limit); ``None`` means all rows on. Either block may have zero rows. A NamedTuple, so it
    is a pytree and can be passed through ``jit``/``vmap``.
    """

    A: jnp.ndarray
    b: jnp.ndarray
    D: jnp.ndarray
    f: jnp.ndarray
    eq_mask: Optional[jnp.ndarray] = None
    ineq_mask: Optional[jnp.ndarray] = None

    @property
    def nx(self) -> int:
        return self.A.shape[-1] if self.A.shape[-1] else self.D.shape[-1]

    @property
    def neq(self) -> int:
        return self.A.shape[-2]

    @property
    def nin(self) -> int:
        return self.D.shape[-2]

    def masks(self):
        """Both masks as bool arrays (all-on where ``None``)."""
        em = jnp.ones(self.A.shape[:-1], bool) if self.eq_mask is None else jnp.asarray(self.eq_mask, bool)
        im = jnp.ones(self.D.shape[:-1], bool) if self.ineq_mask is None else jnp.asarray(self.ineq_mask, bool)
        return em, im


def equality_task(A, b, mask=None) -> Task:
    """A level with equality rows only."""
    A = jnp.asarray(A)
    return Task(A, jnp.asarray(b), jnp.zeros((0, A.shape[-1]), A.dtype), jnp.zeros((0,), A.dtype), mask, None)


def inequality_task(D, f, mask=None) -> Task:
    """A level with inequality rows only."""
    D = jnp.asarray(D)
    return Task(jnp.zeros((0, D.shape[-1]), D.dtype), jnp.zeros((0,), D.dtype), D, jnp.asarray(f), None, mask)
