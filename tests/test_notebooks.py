"""The notebooks: stored clean, Colab-ready, and each one executes top to bottom (small settings).

Execution uses a kernel spec written for this interpreter (``sys.executable``), so the notebooks
run in the same environment as the tests whatever ``python`` on the PATH is. The kernel gets
``WBCL_NOTEBOOK_SMALL=1`` (the notebooks shrink their settings), ``JAX_PLATFORMS=cpu``,
``MUJOCO_GL=egl``, ``XLA_FLAGS=--xla_backend_optimization_level=0`` unless already set, and a JAX
compilation cache shared by the four kernels. After the notebook, a probe cell prints a few of its
variables as JSON; each notebook's last cell asserts what the notebook claims and sets
``NOTEBOOK_OK``.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import nbformat
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
ALL = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
EXPECTED = ["01_robot_and_env.ipynb", "02_hqp_solver.ipynb", "03_training.ipynb", "04_constraint_studies.ipynb"]
CELL_TIMEOUT_S = 600

# Per notebook: a JSON-printable expression evaluated in the kernel after the last cell, and
# the least number of pictures (PNG/GIF outputs) the notebook must display.
PROBES = {
    "01_robot_and_env.ipynb": ("{'frames': list(frames.shape), 'o': roll.obs['state'].shape[-1], "
                               "'d': roll.obs['privileged'].shape[-1], 'e': roll.obs['estimator_target'].shape[-1]}",
                               3),
    "02_hqp_solver.ipynb": ("{'order_a': [float(v) for v in res_a.x], 'order_b': [float(v) for v in res_b.x], "
                            "'fz_sum': float(fz_sum), 'weight': float(weight)}", 2),
    "03_training.ipynb": ("{'records': len(metrics['iteration']), 'iterations': int(status['iteration']), "
                          "'checkpoint': status['checkpoint']}", 1),
    "04_constraint_studies.ipynb": ("{'cases': sorted(results)}", 2),
}


def test_every_notebook_is_listed():
    assert ALL == EXPECTED, ALL


@pytest.mark.parametrize("name", EXPECTED)
def test_stored_clean_and_colab_ready(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for c in code:
        assert c.get("outputs", []) == [] and c.get("execution_count") is None, f"{name}: stored with outputs"
    setup = code[0].source
    assert '"google.colab" in sys.modules' in setup and "pip" in setup, f"{name}: first code cell is not the setup"
    assert "WBCL_NOTEBOOK_SMALL" in setup
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# ")
    assert "NOTEBOOK_OK = True" in code[-1].source, f"{name}: the last cell must check the notebook's claims"


@pytest.fixture(scope="module")
def kernel_manager_factory(tmp_path_factory):
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    kdir = tmp_path_factory.mktemp("kernels")
    spec_dir = kdir / "wbcl-test"
    spec_dir.mkdir()
    # A compilation cache shared by the four kernels (fresh per test session unless the caller
    # names one): notebook 04 reuses notebook 03's env-reset program instead of compiling it again.
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(tmp_path_factory.mktemp("jax_cache"))
    env = {"WBCL_NOTEBOOK_SMALL": "1", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1",
           "JAX_COMPILATION_CACHE_DIR": cache,
           # XLA's CPU backend at optimisation level 0 compiles ~40% faster and runs ~3x slower:
           # the right trade for these tiny settings, where compiling is nearly all the time.
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "--xla_backend_optimization_level=0")}
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "wbcl_jax tests", "language": "python", "env": env}))
    ksm = KernelSpecManager(kernel_dirs=[str(kdir)])

    def make():
        return KernelManager(kernel_name="wbcl-test", kernel_spec_manager=ksm)

    return make


def _pictures(nb) -> int:
    n = 0
    for c in nb.cells:
        for o in c.get("outputs", []):
            data = o.get("data", {})
            n += int("image/png" in data or "image/gif" in data or
                     ("text/html" in data and "<img" in str(data["text/html"])))
    return n


@pytest.mark.slow
@pytest.mark.parametrize("name", EXPECTED)
def test_notebook_executes(name, kernel_manager_factory):
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    probe, min_pictures = PROBES[name]
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json as _json, resource as _res\nassert NOTEBOOK_OK is True\n_ru = _res.getrusage(_res.RUSAGE_SELF)\n"
        "print('PROBE' + _json.dumps({'cpu_s': _ru.ru_utime + _ru.ru_stime, **(" + probe + ")}))"))
    client = NotebookClient(nb, km=kernel_manager_factory(), timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    t0 = time.time()
    client.execute()  # raises CellExecutionError (with the traceback) on any failing cell
    wall = time.time() - t0
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.get("output_type") == "stream")
    line = next(ln for ln in text.splitlines() if ln.startswith("PROBE"))
    got = json.loads(line[len("PROBE"):])
    print(f"{name}: {wall:.1f} s wall, {got['cpu_s']:.1f} s CPU in the kernel")
    assert _pictures(nb) >= min_pictures, f"{name}: expected at least {min_pictures} pictures"
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    if name == "01_robot_and_env.ipynb":
        assert (got["o"], got["d"], got["e"]) == (64, 76, 10)
        assert got["frames"][1:] == [240, 320, 3] and got["frames"][0] > 1
    elif name == "02_hqp_solver.ipynb":
        # the priority decides which equality holds: swapping the levels moves the point
        assert max(abs(a - b) for a, b in zip(got["order_a"], got["order_b"])) > 0.5
        assert abs(got["fz_sum"] - got["weight"]) < 0.1 * got["weight"]
    elif name == "03_training.ipynb":
        assert got["records"] == got["iterations"] >= 2
        assert pathlib.Path(got["checkpoint"]).name.startswith("step_")
    elif name == "04_constraint_studies.ipynb":
        assert len(got["cases"]) >= 3
