"""Checkpoints of the whole training state (orbax), atomic, verified, restorable bit-exactly.

Layout: ``DIR/step_<iteration:08d>/`` holding ``state/`` (orbax StandardCheckpointHandler, one
array per leaf of the flattened :class:`TrainState`) and ``meta.json`` (format version, config,
git revision, curriculum schedule, and per leaf its path, shape, dtype and sha256).

A save is written into ``DIR/.tmp-*`` and renamed into place only once complete, so a save that
fails (crash, full disk, exception) leaves the previous checkpoints untouched; older steps are
pruned only after a successful save (``keep`` newest kept). Restore checks the format, that
every leaf matches the expected structure (paths, shapes, dtypes: "incompatible"), and the
checksums ("corrupt"), raising :class:`CheckpointError` naming the path and the problem.
Arrays are gathered to the host before saving, so a checkpoint from a multi-device run restores
on one device and back (the caller re-shards).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import re
import shutil
import subprocess
import time
import uuid
from typing import Any

import jax
import numpy as np

FORMAT = "wbcl_jax.train_state/1"
_STEP_RE = re.compile(r"^step_(\d{8})$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt or incompatible (message names the path)."""


def _paths_and_leaves(tree):
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(p) for p, _ in flat], [x for _, x in flat], treedef


def _sha(x: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()


def git_revision(cwd: str | os.PathLike | None = None) -> str:
    """HEAD (+ "-dirty"), or ``WBCL_GIT_REVISION`` when set: a copied checkout (the device machine's)
    may carry a stale ``.git``, so the caller names the revision it copied."""
    if os.environ.get("WBCL_GIT_REVISION"):
        return os.environ["WBCL_GIT_REVISION"]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd or pathlib.Path(__file__).parent,
                             capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd or pathlib.Path(__file__).parent, capture_output=True, text=True,
                               timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _checkpointer():
    import orbax.checkpoint as ocp

    # Synchronous: the rename into place below must follow a finished write.
    return ocp.Checkpointer(ocp.StandardCheckpointHandler())


def list_checkpoints(directory) -> list[pathlib.Path]:
    """Complete checkpoints in ``directory``, oldest first (temporary/partial ones are ignored)."""
    d = pathlib.Path(directory)
    if not d.is_dir():
        return []
    out = [p for p in d.iterdir() if _STEP_RE.match(p.name) and (p / "meta.json").is_file()]
    return sorted(out, key=lambda p: int(_STEP_RE.match(p.name).group(1)))


def latest(directory) -> pathlib.Path | None:
    ckpts = list_checkpoints(directory)
    return ckpts[-1] if ckpts else None


def save(directory, state: Any, step: int, *, meta: dict | None = None, keep: int = 3) -> pathlib.Path:
    """Writes ``state`` as ``directory/step_<step>`` atomically; returns its path."""
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).resolve()  # orbax requires absolute paths
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / f"step_{int(step):08d}"
    tmp = directory / f".tmp-{final.name}-{uuid.uuid4().hex[:8]}"
    paths, leaves, _ = _paths_and_leaves(state)
    host = [np.asarray(x) for x in jax.device_get(leaves)]
    try:
        tmp.mkdir()
        # Zero-size arrays (empty MJX fields) live in meta.json only: orbax refuses them.
        arrays = {f"leaf_{i:05d}": x for i, x in enumerate(host) if x.size}
        _checkpointer().save(tmp / "state", args=ocp.args.StandardSave(arrays))
        info = {
            "format": FORMAT, "step": int(step), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "git_revision": git_revision(),
            "leaves": [{"path": p, "shape": list(x.shape), "dtype": str(x.dtype), "sha256": _sha(x)}
                       for p, x in zip(paths, host)],
            **(meta or {}),
        }
        with open(tmp / "meta.json", "w") as f:
            json.dump(info, f, indent=1, default=str)
            f.flush()
            os.fsync(f.fileno())
        if final.exists():  # re-saving a step: move the old one aside first, drop it only after
            old = directory / f".old-{final.name}-{uuid.uuid4().hex[:8]}"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _prune(directory, keep)
    return final


def _prune(directory: pathlib.Path, keep: int):
    ckpts = list_checkpoints(directory)
    for p in ckpts[: max(len(ckpts) - max(keep, 1), 0)]:
        shutil.rmtree(p, ignore_errors=True)
    for p in directory.glob(".tmp-*"):  # leftovers of failed saves
        shutil.rmtree(p, ignore_errors=True)


def read_meta(path) -> dict:
    path = pathlib.Path(path).resolve()
    mfile = path / "meta.json"
    if not mfile.is_file():
        raise CheckpointError(f"{path}: not a checkpoint (no meta.json)")
    try:
        meta = json.loads(mfile.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: corrupt checkpoint: meta.json is not valid JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: incompatible checkpoint: format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                              f"expected {FORMAT!r}")
    return meta


def restore_leaves(path) -> tuple[dict[str, np.ndarray], dict]:
    """All leaves of a checkpoint by path string, checksums verified; and its metadata."""
    path = pathlib.Path(path).resolve()
    meta = read_meta(path)
    try:
        raw = _checkpointer().restore(path / "state")
    except Exception as e:  # orbax/tensorstore raise many types for damaged files
        raise CheckpointError(f"{path}: corrupt checkpoint: the array data could not be read "
                              f"({type(e).__name__}: {str(e)[:300]})") from e
    leaves = {}
    for i, m in enumerate(meta["leaves"]):
        key = f"leaf_{i:05d}"
        if 0 in m["shape"]:
            leaves[m["path"]] = np.zeros(m["shape"], np.dtype(m["dtype"]))
            continue
        if key not in raw:
            raise CheckpointError(f"{path}: corrupt checkpoint: array {key} ({m['path']}) missing")
        x = np.asarray(raw[key])
        if list(x.shape) != m["shape"] or str(x.dtype) != m["dtype"] or _sha(x) != m["sha256"]:
            raise CheckpointError(f"{path}: corrupt checkpoint: {m['path']} does not match its recorded "
                                  f"shape/dtype/checksum")
        leaves[m["path"]] = x
    return leaves, meta


def restore(path, template: Any, *, allow_extra: bool = False) -> tuple[Any, dict]:
    """Restores a checkpoint into the structure of ``template`` (same paths, shapes, dtypes).

    ``allow_extra`` ignores arrays the template lacks (restoring the learner part of a full
    training-state checkpoint); every array the template has must still be there and match.
    """
    path = pathlib.Path(path).resolve()
    leaves, meta = restore_leaves(path)
    paths, tleaves, treedef = _paths_and_leaves(template)
    problems = []
    missing = [p for p in paths if p not in leaves]
    extra = [] if allow_extra else [p for p in leaves if p not in set(paths)]
    if missing:
        problems.append(f"{len(missing)} expected arrays missing (e.g. {missing[:3]})")
    if extra:
        problems.append(f"{len(extra)} unexpected arrays (e.g. {extra[:3]})")
    out = []
    for p, t in zip(paths, tleaves):
        if p not in leaves:
            continue
        x = leaves[p]
        shape, dtype = tuple(np.shape(t)), np.dtype(getattr(t, "dtype", np.asarray(t).dtype))
        if x.shape != shape or x.dtype != dtype:
            problems.append(f"{p}: checkpoint has {x.dtype}{list(x.shape)}, expected {dtype}{list(shape)}")
        out.append(x)
    if problems:
        raise CheckpointError(f"{path}: incompatible checkpoint (different config, network or env?): "
                              + "; ".join(problems[:5]) + (f"; ... {len(problems) - 5} more" if len(problems) > 5 else ""))
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in out]), meta
