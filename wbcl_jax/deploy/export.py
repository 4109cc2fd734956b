"""Deployable artefacts: the trained networks and the whole-body follower as ``jax.export`` files.

``export_policy(policy, "policy.zip")`` writes the student path (student encoder sigma + body
policy pi_b + estimator pi_e, with the observation normaliser; the parameters are constants in
the program) as one serialised StableHLO function

    (o_t (64,) float32, o_[t-k:t] (k+1, 64) float32) -> (action (18,), e_hat (10,))

and a ``meta.json`` with what a controller needs around it (history length, action scale, policy
period, default pose, method). :class:`ExportedPolicy` loads it with ``jax.export.deserialize``
alone: no flax, no brax, no training code. Actions are the distribution's mode (deterministic).

``export_follower(wbc, "follower.zip")`` does the same for ``WholeBodyFollower.solve_terms`` on
the C engine's dynamics terms, lowered for the CPU as the controller's packed tick (inputs in one
float32 vector, ``controllers.pack_inputs``): the configuration (stack, limits, soil, friction
override) is frozen into the program. Its state (warm-start active sets and counters) travels as
two flat arrays (int32, float32) that the caller passes back each tick.

Both files are zip archives (``meta.json`` + ``*.jaxexport``), so they can be inspected by hand.
"""

from __future__ import annotations

import dataclasses
import io
import json
import pathlib
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

POLICY_FORMAT = "wbcl_jax.policy_export/1"
FOLLOWER_FORMAT = "wbcl_jax.follower_export/2"  # /2: the packed tick (inputs and state packed)
OBS_SIZE = 64
EST_SIZE = 10
TERM_FIELDS = ("M", "h", "J", "Jdqd", "foot_pos", "q", "qd", "qvel", "base_rot")
INPUT_FIELDS = ("target", "kp", "kd", "contact", "friction")


class ExportError(RuntimeError):
    """An export file that cannot be used (message names the path)."""


def _write_zip(path, meta: dict, blobs: dict[str, bytes]) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("meta.json", json.dumps(meta, indent=1, default=str))
        for name, b in blobs.items():
            z.writestr(name, bytes(b))
    tmp.replace(path)  # a failed export leaves no half-written file under the final name
    return path


def _read_zip(path, fmt: str) -> tuple[dict, zipfile.ZipFile]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such export file")
    try:
        z = zipfile.ZipFile(path)
        meta = json.loads(z.read("meta.json"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: not an export file ({e})") from e
    if meta.get("format") != fmt:
        raise ExportError(f"{path}: format {meta.get('format')!r}, expected {fmt!r}")
    return meta, z


def _deserialize(z: zipfile.ZipFile, name: str, path):
    try:
        return jax.export.deserialize(bytearray(z.read(name)))
    except Exception as e:  # flatbuffer/MLIR errors have many types
        raise ExportError(f"{path}: cannot deserialise {name} ({type(e).__name__}: {e})") from e


# ---------------------------------------------------------------------------------- policy
def policy_program(policy):
    """The student path of a :class:`wbcl_jax.rl.policy.Policy` as a function of two arrays."""

    def act(state, history):
        action, aux = policy.student({"state": state, "history": history})
        return action, aux["e_hat_vector"]

    return act


def export_policy(policy, path) -> pathlib.Path:
    """Serialises ``policy``'s student + estimator (deterministic actions) to ``path`` (a zip)."""
    from wbcl_jax import robot as robot_lib
    from wbcl_jax.rl.checkpoint import git_revision

    k1 = policy.history_length + 1
    env_cfg = policy.cfg.env_config()
    specs = (jax.ShapeDtypeStruct((OBS_SIZE,), jnp.float32), jax.ShapeDtypeStruct((k1, OBS_SIZE), jnp.float32))
    exp = jax.export.export(jax.jit(policy_program(policy)), platforms=["cpu"])(*specs)
    spec = robot_lib.robot_spec(robot_lib.load_model(env_cfg.scene))
    meta = {
        "format": POLICY_FORMAT, "history_length": policy.history_length, "obs_size": OBS_SIZE,
        "estimate_size": EST_SIZE, "action_scale": env_cfg.action_scale, "policy_dt": env_cfg.ctrl_dt,
        "method": policy.cfg.networks.method, "trained_follower": policy.cfg.follower,
        "default_pose": [float(x) for x in spec.default_pose], "joint_names": list(spec.joint_names),
        "source_step": policy.meta.get("step"), "source_git_revision": policy.meta.get("git_revision"),
        "git_revision": git_revision(), "config": policy.cfg.to_dict(),
    }
    return _write_zip(path, meta, {"student.jaxexport": exp.serialize()})


@dataclasses.dataclass(frozen=True, eq=False)
class ExportedPolicy:
    """A loaded policy export: ``act(o_t, history) -> (action (18,), e_hat (10,))`` as numpy."""

    path: str
    meta: dict
    exported: object

    @classmethod
    def load(cls, path) -> "ExportedPolicy":
        meta, z = _read_zip(path, POLICY_FORMAT)
        with z:
            exp = _deserialize(z, "student.jaxexport", path)
        return cls(str(path), meta, exp)

    def __post_init__(self):
        object.__setattr__(self, "_call", jax.jit(self.exported.call))

    @property
    def history_length(self) -> int:
        return int(self.meta["history_length"])

    @property
    def action_scale(self) -> float:
        return float(self.meta["action_scale"])

    @property
    def policy_dt(self) -> float:
        return float(self.meta["policy_dt"])

    @property
    def method(self) -> str:
        return str(self.meta["method"])

    @property
    def trained_follower(self) -> str:
        return str(self.meta["trained_follower"])

    @property
    def trained_gains(self) -> tuple[float, float] | None:
        from wbcl_jax.deploy.controllers import trained_gains

        return trained_gains(self.trained_follower, self.meta.get("config", {}).get("wbc"))

    def act(self, state, history):
        a, e = self._call(np.asarray(state, np.float32), np.asarray(history, np.float32))
        return np.asarray(a), np.asarray(e)


# ---------------------------------------------------------------------------------- follower
def follower_program(wbc):
    """The controller's packed follower tick (``controllers.packed_tick``): ``(buf, si, sf) ->
    (out, si, sf)`` with ``buf`` the inputs packed by ``controllers.pack_inputs`` and the state as
    two flat arrays (``controllers.StatePacking``). Returns ``(tick, packing)``."""
    from wbcl_jax.deploy.controllers import StatePacking, packed_tick

    packing = StatePacking(wbc.init_state())
    return packed_tick(wbc, packing), packing


def export_follower(wbc, path) -> pathlib.Path:
    """Serialises the packed tick of ``wbc.solve_terms`` (its config frozen in) for the CPU to
    ``path`` (a zip)."""
    from wbcl_jax.deploy.controllers import PACK_SIZE
    from wbcl_jax.rl.checkpoint import git_revision

    tick, packing = follower_program(wbc)
    si, sf = (np.asarray(a) for a in packing.pack(wbc.init_state()))
    specs = [jax.ShapeDtypeStruct((PACK_SIZE,), jnp.float32), jax.ShapeDtypeStruct(si.shape, si.dtype),
             jax.ShapeDtypeStruct(sf.shape, sf.dtype)]
    exp = jax.export.export(jax.jit(tick), platforms=["cpu"])(*specs)
    buf = io.BytesIO()
    np.savez(buf, si=si, sf=sf)
    meta = {"format": FOLLOWER_FORMAT, "config": dataclasses.asdict(wbc.config), "term_fields": list(TERM_FIELDS),
            "input_fields": list(INPUT_FIELDS), "pack_size": PACK_SIZE, "git_revision": git_revision()}
    return _write_zip(path, meta, {"follower.jaxexport": exp.serialize(), "state0.npz": buf.getvalue()})


@dataclasses.dataclass(frozen=True, eq=False)
class ExportedFollower:
    """A loaded follower export. ``step(terms, target, kp, kd, contact, friction, state)`` ->
    ``(tau, info, state)``; ``terms`` has the fields of ``dynamics.DynamicsTerms`` (numpy is fine);
    ``state`` is the pair of flat arrays ``init_state()`` gives and each step returns."""

    path: str
    meta: dict
    exported: object
    state0: tuple

    @classmethod
    def load(cls, path) -> "ExportedFollower":
        from wbcl_jax.deploy.controllers import PACK_SIZE

        meta, z = _read_zip(path, FOLLOWER_FORMAT)
        with z:
            exp = _deserialize(z, "follower.jaxexport", path)
            with np.load(io.BytesIO(z.read("state0.npz"))) as f:
                state0 = (f["si"], f["sf"])
        if meta.get("pack_size") != PACK_SIZE:
            raise ExportError(f"{path}: packed for {meta.get('pack_size')} inputs, this version packs {PACK_SIZE}")
        return cls(str(path), meta, exp, state0)

    def __post_init__(self):
        from wbcl_jax.deploy.controllers import PACK_SIZE

        object.__setattr__(self, "_call", jax.jit(self.exported.call))
        object.__setattr__(self, "_buf", np.empty(PACK_SIZE, np.float32))

    @property
    def config(self) -> dict:
        return self.meta["config"]

    @property
    def control_dt(self) -> float:
        return float(self.config["control_dt"])

    @property
    def kp(self) -> float:  # T4's joint gains, frozen in with the config
        return float(self.config["kp"])

    @property
    def kd(self) -> float:
        return float(self.config["kd"])

    def init_state(self):
        # On the device once: the ticks then pass back the arrays the call returned.
        return tuple(jax.device_put(a) for a in self.state0)

    def step(self, terms, target, kp, kd, contact, friction, state):
        from wbcl_jax.deploy.controllers import decode_output, pack_inputs

        out, si, sf = self._call(pack_inputs(terms, target, kp, kd, contact, friction, self._buf), *state)
        return (*decode_output(out), (si, sf))


def load(path):
    """An ExportedPolicy or ExportedFollower, by the file's format."""
    p = pathlib.Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            fmt = json.loads(z.read("meta.json")).get("format")
    except (OSError, zipfile.BadZipFile, KeyError, json.JSONDecodeError, AttributeError) as e:
        raise ExportError(f"{p}: not an export file ({e})") from e
    if fmt == POLICY_FORMAT:
        return ExportedPolicy.load(p)
    if fmt == FOLLOWER_FORMAT:
        return ExportedFollower.load(p)
    raise ExportError(f"{p}: unknown export format {fmt!r}")


__all__ = ["export_policy", "export_follower", "ExportedPolicy", "ExportedFollower", "ExportError",
           "policy_program", "follower_program", "load", "POLICY_FORMAT", "FOLLOWER_FORMAT"]
