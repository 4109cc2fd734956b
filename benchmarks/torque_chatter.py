"""How much a deployment log's torques jump from one control tick to the next (docs/deploy.md, "Torque chatter").

    python -m wbcl_jax.deploy --checkpoint C --config F --duration 4 --command 1 0 0 --log run.npz
    python benchmarks/torque_chatter.py run.npz [more.npz ...] [--json out.json]

Over the second half of each log (walking, past the start), per joint and tick: |tau_t - tau_{t-1}| at the
policy's ticks (new targets) and between them (same targets: what the follower alone changes), the share of
ticks where some joint jumps by more than ``--jump`` N m, and of those between-policy jumps how many come with
a stance change or touch the torque cap.
"""

from __future__ import annotations

import argparse

import numpy as np

from common import write_json


def chatter(log, jump: float = 5.0, cap: float | None = None) -> dict:
    """Statistics of one log (a mapping with ``t``, ``tau``, ``info_policy_tick``, ``info_contact_used``)."""
    tau = np.asarray(log["tau"], float)
    t = np.asarray(log["t"], float)
    policy = np.asarray(log["info_policy_tick"]).astype(bool)[1:]
    half = (t >= t[-1] / 2)[1:]
    d = np.abs(np.diff(tau, axis=0))
    stance = np.asarray(log["info_contact_used"]) > 0.5
    stance_change = np.any(stance[1:] != stance[:-1], axis=1)
    cap = float(np.abs(tau).max()) if cap is None else cap
    at_cap = np.any(np.abs(tau[1:]) >= cap - 0.1, axis=1) | np.any(np.abs(tau[:-1]) >= cap - 0.1, axis=1)
    # Back-and-forth: of the joint jumps above ``jump`` followed by another at the next tick, the share reversing.
    sd = np.diff(tau, axis=0)
    big = (np.abs(sd[:-1]) > jump) & (np.abs(sd[1:]) > jump) & (~policy & half)[:-1, None] & (~policy & half)[1:, None]
    out = {"cap": cap, "reversing": float(np.mean(np.sign(sd[:-1][big]) != np.sign(sd[1:][big]))) if big.any() else 0.0,
           "jump_pairs": int(big.sum())}
    for name, sel in (("policy_ticks", policy & half), ("between_policy_ticks", ~policy & half)):
        x = d[sel]
        jumps = sel & (d.max(1) > jump)
        out[name] = dict(n=int(sel.sum()), p50=float(np.median(x)), p99=float(np.percentile(x, 99)), max=float(x.max()),
                         jump_share=float(np.mean(x.max(1) > jump)),
                         jumps_with_stance_change=float(np.mean(stance_change[jumps])) if jumps.any() else 0.0,
                         jumps_at_cap=float(np.mean(at_cap[jumps])) if jumps.any() else 0.0)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--jump", type=float, default=5.0, help="N m: a tick counts as a jump above this, in some joint")
    ap.add_argument("--cap", type=float, default=None, help="the torque cap (default: the largest |tau| in the log)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = {}
    for p in a.logs:
        r = res[p] = chatter(np.load(p, allow_pickle=True), a.jump, a.cap)
        print(f"{p} (cap {r['cap']:.1f} N m; between policy ticks, joint jumps followed by another: {r['jump_pairs']}, "
              f"{r['reversing']:.2f} of them reversing)")
        for k in ("policy_ticks", "between_policy_ticks"):
            s = r[k]
            print(f"  {k:21s} n {s['n']:4d}  |dtau| p50 {s['p50']:.3f}  p99 {s['p99']:.2f}  max {s['max']:.2f} N m; "
                  f"ticks with a jump > {a.jump:g} N m {s['jump_share']:.3f} (with a stance change "
                  f"{s['jumps_with_stance_change']:.2f}, at the cap {s['jumps_at_cap']:.2f})")
    write_json(a.json, res)


if __name__ == "__main__":
    main()
