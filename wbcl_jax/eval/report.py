"""Writing an experiment's result: Markdown table, CSV (rows and episodes), JSON, PNG plots."""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
import pathlib
import platform
import sys

from wbcl_jax.eval.experiments import Result

PERCENT = {"slope_success", "stairs_success"}


def fmt(key: str, v) -> str:
    """One Markdown cell: nan as '-', success rates as percentages, floats to 3 significant places."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int,)) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        if key in PERCENT:
            return f"{100 * v:.0f} %"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def cell(key: str, row: dict) -> str:
    """A row's cell; a success rate with its interval (row keys KEY_lo, KEY_hi) as '60 % (31-83)'."""
    text = fmt(key, row.get(key, ""))
    lo, hi = row.get(f"{key}_lo"), row.get(f"{key}_hi")
    if key in PERCENT and isinstance(lo, float) and isinstance(hi, float) and math.isfinite(lo) and math.isfinite(hi):
        text += f" ({100 * lo:.0f}-{100 * hi:.0f})"
    return text


def markdown_table(res: Result) -> str:
    head = "| " + " | ".join(h for _, h in res.columns) + " |"
    sep = "| " + " | ".join("---" for _ in res.columns) + " |"
    body = ["| " + " | ".join(cell(k, r) for k, _ in res.columns) + " |" for r in res.rows]
    return "\n".join([head, sep, *body])


def machine() -> str:
    import jax

    cpu = platform.processor() or platform.machine()
    return (f"{platform.node()} ({platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, {cpu}); "
            f"MuJoCo C engine plant, jax backend {jax.default_backend()}")


def _git() -> str:
    from wbcl_jax.rl.checkpoint import git_revision

    return git_revision()


def meta(res: Result, argv=None) -> dict:
    return {"experiment": res.name, "title": res.title,
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "machine": machine(), "git": _git(), "command": " ".join(argv if argv is not None else sys.argv),
            "checkpoints": res.checkpoints, "skipped": res.skipped, "notes": res.notes}


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):
        return _jsonable(v.item())
    return v


def write_csv(path: pathlib.Path, rows: list[dict]):
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})


def write(res: Result, out: pathlib.Path, argv=None) -> dict[str, pathlib.Path]:
    """Writes OUT/<name>.md, .csv, _episodes.csv, .json and one PNG per plot; returns the paths."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    m = meta(res, argv)
    paths = {}
    for stem, plot in res.plots.items():
        p = out / f"{stem}.png"
        plot(p)
        paths[stem] = p
    md = [f"# {res.title}", "", markdown_table(res), ""]
    md += [f"- {n}" for n in res.notes]
    md += ["- checkpoints: " + ", ".join(f"{k}: `{v}`" for k, v in res.checkpoints.items())]
    md += [f"- {s}" for s in res.skipped]
    md += [f"- machine: {m['machine']}", f"- git: `{m['git']}`, {m['date']}", f"- command: `{m['command']}`", ""]
    md += [f"![{stem}]({p.name})" for stem, p in paths.items()]
    paths["md"] = out / f"{res.name}.md"
    paths["md"].write_text("\n".join(md) + "\n")
    paths["csv"] = out / f"{res.name}.csv"
    write_csv(paths["csv"], res.rows)
    paths["episodes_csv"] = out / f"{res.name}_episodes.csv"
    write_csv(paths["episodes_csv"], res.episodes)
    paths["json"] = out / f"{res.name}.json"
    doc = dict(m, rows=[{k: _jsonable(v) for k, v in r.items()} for r in res.rows],
               episodes=[{k: _jsonable(v) for k, v in r.items()} for r in res.episodes])
    paths["json"].write_text(json.dumps(doc, indent=1) + "\n")
    return paths
