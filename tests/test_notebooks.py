"""The teaching notebooks (notebooks/*.ipynb) and the module helpers they call.

Every notebook is executed top to bottom in FAST mode (INTENTVLA_FAST=1: tiny budgets, one
torch thread) by nbclient, on a kernel of *this* interpreter, with the kernel's working
directory notebooks/ (as Jupyter opens them); a cell error fails the test. The executed copy is
never written back. About a minute for all three on one thread.

The same file executes them for real, outputs written into the notebooks (what gets committed):

    .venv/bin/python tests/test_notebooks.py --full --inplace      # about 12 minutes on 2 cores
"""
import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK_DIR = os.path.join(ROOT, "notebooks")
NOTEBOOKS = ("01_aliasing.ipynb", "02_train_and_compare.ipynb", "03_mode_switching.ipynb",
             "04_window_coverage.ipynb")
MAX_BYTES = 2 * 1024 * 1024
CELL_TIMEOUT_S = 900
sys.path.insert(0, ROOT)
sys.path.insert(0, NOTEBOOK_DIR)

import intentvla_mini as ivm  # noqa: E402
import intentvla_policy as ivp  # noqa: E402
import toy_env  # noqa: E402
import train_toy as tt  # noqa: E402
import lesson_helpers as lh  # noqa: E402


def execute(path: str, fast: bool = True, timeout: int = CELL_TIMEOUT_S):
    """Execute one notebook top to bottom and return it (nbformat node) with its outputs.

    The kernel is this interpreter's ipykernel, from a kernel spec written to a temporary
    folder, so a python3 kernel spec of another Python (user or system Jupyter paths) is never
    picked. It inherits this process's environment, plus INTENTVLA_FAST=1 and one thread
    (OMP / MKL) when ``fast``. Raises nbclient's CellExecutionError on a cell error."""
    import nbformat
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    env = dict(os.environ)
    if fast:
        env.update(INTENTVLA_FAST="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    else:
        env.pop("INTENTVLA_FAST", None)
    nb = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory() as specs:
        write_kernel_spec(os.path.join(specs, "intentvla-mini"))
        km = KernelManager(kernel_name="intentvla-mini",
                           kernel_spec_manager=KernelSpecManager(kernel_dirs=[specs]))
        client = NotebookClient(nb, km=km, timeout=timeout, kernel_name="intentvla-mini",
                                resources={"metadata": {"path": os.path.dirname(os.path.abspath(path))}})
        client.execute(env=env)
    return nb


def _stdout(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []) if o.get("output_type") == "stream")


# ----------------------------------------------------------------------------- the notebooks
@pytest.mark.parametrize("name", NOTEBOOKS)  # in order: 03 reuses 02's FAST run
def test_notebook_runs_top_to_bottom_in_fast_mode(name):
    pytest.importorskip("nbclient", reason="pip install -r requirements-dev.txt (nbclient, ipykernel)")
    t0 = time.time()
    nb = execute(os.path.join(NOTEBOOK_DIR, name))
    out = _stdout(nb)
    assert "FAST mode" in out
    if name.startswith("03"):  # the table the issue asks for
        for column in ("task", "M", "theory 1-1/M", "frame-only P_switch", "IntentVLA-mini P_switch"):
            assert column in out
        assert "MoveBlockToOppositeGrid" in out
    if name.startswith("04"):  # coverage beside the suite's results, for every task
        assert "coverage" in out and "records from results" in out and "PickFlashedBlock" in out
    print(f"{name}: {time.time() - t0:.1f}s")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_notebook_is_small_and_valid(name):
    path = os.path.join(NOTEBOOK_DIR, name)
    assert os.path.getsize(path) < MAX_BYTES, f"{name}: {os.path.getsize(path):,} bytes"
    with open(path) as f:
        nb = json.load(f)
    assert nb["nbformat"] == 4 and nb["cells"][0]["cell_type"] == "markdown"
    assert "notebook_setup()" in "".join(nb["cells"][1]["source"])  # FAST switch, threads
    # Committed with the outputs of a full run (not FAST), every code cell executed, no error.
    outputs = [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])]
    assert all(c.get("execution_count") for c in nb["cells"] if c["cell_type"] == "code")
    assert not [o for o in outputs if o["output_type"] == "error"]
    assert "full mode" in "".join("".join(o.get("text", "")) for o in outputs)


def test_notebook_3_prints_the_mode_switch_table():
    with open(os.path.join(NOTEBOOK_DIR, "03_mode_switching.ipynb")) as f:
        source = "".join("".join(c["source"]) for c in json.load(f)["cells"] if c["cell_type"] == "code")
    assert "print(lh.format_mode_switch_table(" in source
    assert "opposite_grid_job()" in source and "load_or_train(lh.default_job())" in source
    header = lh.format_mode_switch_table([]).splitlines()[0]
    for column in ("task", "M", "theory 1-1/M", "frame-only P_switch", "IntentVLA-mini P_switch"):
        assert column in header


# ----------------------------------------------------------------------------- the helpers
def _tiny_policy(variant="intent"):
    torch.manual_seed(0)
    return ivp.IntentVLAPolicy(ivm.IntentVLAConfig(variant=variant, d_model=32, history_dim=32, n_dit_layers=2,
                                                   history_k=4, instructions=tt.TOY_INSTRUCTIONS)).eval()


def test_capture_fusion_attention_returns_weights_and_leaves_the_output_unchanged():
    policy = _tiny_policy()
    env = toy_env.make_env("MoveBlockOutAndBack")
    obs, _ = env.reset(seed=0)
    torch.manual_seed(1)
    plain = policy.sample_chunks(obs, 3)
    with lh.capture_fusion_attention(policy) as weights:
        torch.manual_seed(1)
        caught = policy.sample_chunks(obs, 3)
    assert "forward" not in vars(policy.model.fusion.attn)  # the patch is gone afterwards
    np.testing.assert_allclose(caught, plain, atol=1e-5)
    assert len(weights) == 1
    w = weights[0]
    assert w.shape[:2] == (1, policy.config.n_heads) and w.shape[-1] == 5 * policy.config.history_k
    np.testing.assert_allclose(w.sum(-1).numpy(), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="intent"):
        with lh.capture_fusion_attention(_tiny_policy("frame")):
            pass


def test_embeddings_have_one_row_per_frame():
    demos = toy_env.collect_demos("MoveBlockOutAndBack", 2, seed=0)
    policy = _tiny_policy()
    rows = np.flatnonzero(demos.ambiguous)[:7]
    assert lh.context_embeddings(policy, demos.images[rows]).shape == (7, 32)
    h = lh.history_embeddings(policy, demos.images, demos.episode, demos.step, rows=rows)
    assert h.shape == (7, 32) and torch.isfinite(h).all()


def test_nearest_neighbours_exclude_the_own_episode():
    # Two episodes; frame features equal across intents (perfect aliasing) within an episode.
    feats = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0]], np.float32)
    episode, step, intent = np.array([0, 0, 1, 1]), np.array([0, 9, 0, 9]), np.array([0, 1, 0, 1])
    cross = lh.nearest_neighbours(feats, episode, step, intent, [0, 1, 2, 3], k=2)
    np.testing.assert_allclose(cross["different"], 0.5)  # the other episode's two frames
    np.testing.assert_allclose(cross["chance"], 0.5)
    intra = lh.nearest_neighbours(feats, episode, step, intent, [0, 1, 2, 3], k=1,
                                  protocol="intra", min_gap=5)
    np.testing.assert_allclose(intra["different"], 1.0)  # the twin of the other intent
    np.testing.assert_allclose(intra["d_diff"], 0.0, atol=1e-6)
    assert np.isnan(intra["d_same"]).all()


def test_p_switch_pairs_stay_inside_one_window():
    fake = {"task": "IntentVLAMini/MoveBlockOutAndBack-v0", "seed": 0,
            "ambiguous": np.array([0, 1, 1, 1, 0, 1, 1], bool), "intent": np.array([0, 0, 0, 0, 1, 1, 1]),
            "num_intents": np.array([1, 2, 2, 2, 1, 2, 2]),
            "chunk_intents": {"p": np.array([[-2, -2], [0, 1], [0, 0], [1, 1], [-2, -2], [1, 1], [1, 1]])}}
    assert lh.window_segments(fake) == [(1, 3), (5, 6)]
    np.testing.assert_allclose(lh.intent_probabilities(fake, "p")[1], [0.5, 0.5])
    np.testing.assert_allclose(lh.p_switch_pairs(fake, "p", 1), [0.5, 1.0, 0.0])  # never 3 -> 5
    np.testing.assert_allclose(lh.p_switch_pairs(fake, "p", 2), [0.5])
    row, = lh.mode_switch_rows([fake], {"frame-only": "p", "IntentVLA-mini": "p"}, r=1)
    assert (row["M"], row["theory"], row["pairs"]) == (2, 0.5, {"frame-only": 3, "IntentVLA-mini": 3})
    assert lh.count_intents([1, -1, 1]) == {-1: 1, 1: 2}


def test_planned_path_and_aliased_frames():
    path = lh.planned_path((0.0, 0.0), np.array([[1.0, 0.0, 1.0]] * 3 + [[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(path[:, 1], 0.0)
    np.testing.assert_allclose(path[:, 0], [0, 0.07, 0.14, 0.21, 0.14])
    for task in ("MoveBlockOutAndBack", "MoveBlockToOtherGrid"):
        pair = lh.aliased_frames(task, seed=3)
        assert len(set(pair["intents"])) == 2 and pair["max_abs_diff"] <= 1
    centre = lh.aliased_frames("MoveBlockToOppositeGrid", seed=3, centre=True)
    assert sorted(centre["intents"]) == [0, 1, 2, 3] and centre["max_abs_diff"] <= 1


def test_fast_configs_and_the_stored_run_check(tmp_path, monkeypatch):
    monkeypatch.delenv(lh.FAST_ENV_VAR, raising=False)
    assert lh.default_job() == tt.TrainConfig()  # full mode: exactly the README's default job
    monkeypatch.setenv(lh.FAST_ENV_VAR, "1")
    fast = lh.default_job()
    assert lh.fast_mode() and fast.out == "runs/fast_default" and fast.threads == 1
    assert lh.opposite_grid_job().task_ids() == [lh.OPPOSITE_GRID_TASK]
    cfg = tt.TrainConfig(out=str(tmp_path), n_demos=10, eval_episodes=1)
    assert "missing" in lh.stored_run_mismatch(cfg)
    tt.write_run_record(cfg, finished=True)
    records = [{"policy": v, "task": t, "code_version": tt.code_version(),
                "config": {"train": {**tt.training_fields(cfg), "eval_episodes": 1, "model_samples": 16,
                                     "history_ablation": "none"},
                           "model": cfg.model_config(v).to_dict()}}
               for v in cfg.variants() for t in cfg.task_ids()]
    (tmp_path / "results.json").write_text(json.dumps(records))
    assert "missing" in lh.stored_run_mismatch(cfg)  # no policy folders yet
    for v in cfg.variants():
        _tiny_policy(v).save_pretrained(tmp_path / v)
    assert lh.stored_run_mismatch(cfg) == ""
    assert "n_demos" in lh.stored_run_mismatch(tt.TrainConfig(out=str(tmp_path), n_demos=11, eval_episodes=1))
    for key, value, why in (("code_version", "0" * 16, "other task or model code"),
                            ("model", {"geometry_dim": 12}, "another model config")):
        changed = [dict(r) for r in records]
        if key == "model":
            changed[0]["config"] = {**changed[0]["config"], "model": value}
        else:
            changed[0][key] = value
        (tmp_path / "results.json").write_text(json.dumps(changed))
        assert why in lh.stored_run_mismatch(cfg)


# ----------------------------------------------------------------------------- command line
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Execute the teaching notebooks top to bottom.")
    parser.add_argument("notebooks", nargs="*", default=[os.path.join(NOTEBOOK_DIR, n) for n in NOTEBOOKS])
    parser.add_argument("--full", action="store_true", help="real budgets (default: FAST mode)")
    parser.add_argument("--inplace", action="store_true", help="write the outputs into the notebooks")
    args = parser.parse_args(argv)
    import nbformat
    for path in args.notebooks:
        t0 = time.time()
        nb = execute(path, fast=not args.full)
        if args.inplace:
            nbformat.write(nb, path)
        print(f"{path}: {time.time() - t0:.0f}s, {os.path.getsize(path):,} bytes"
              + (" (written)" if args.inplace else ""))


if __name__ == "__main__":
    main()
