"""The few numbers the README and the docs pages state about the code (task sizes, cue lags,
the default recipe) are the code's: a change of a default fails here, not silently in prose."""
import os
import toy_env
import train_toy as tt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read(*path) -> str:
    with open(os.path.join(ROOT, *path)) as f:
        return f.read()


def prose(*path) -> str:
    """The page with every run of white space as one space (line breaks fall anywhere)."""
    return " ".join(read(*path).split())


def task_rows(text: str) -> dict[str, list[str]]:
    return {cells[0].strip("` "): [c.strip() for c in cells[1:]]
            for cells in (line.strip("|").split("|") for line in text.splitlines() if line.startswith("| `IntentVLAMini/"))}


def test_the_task_tables_are_the_registered_tasks():
    for text, lag_col in ((read("README.md"), None), (read("docs", "tasks.md"), 2)):
        rows = task_rows(text)
        assert set(rows) == set(toy_env.TASKS), set(rows) ^ set(toy_env.TASKS)
        for task_id, cells in rows.items():
            spec = toy_env.TASKS[task_id]
            assert cells[0].replace("-", "_") == spec.family and int(cells[1]) == spec.num_intents, task_id
            if lag_col is not None:
                assert cells[lag_col] == f"1 / {spec.benchmark_cue_lag}", task_id
    assert f"{len(toy_env.TASKS)} tasks" in read("docs", "tasks.md").replace("eight tasks", f"{len(toy_env.TASKS)} tasks")


def test_the_task_constants_the_text_names():
    text = prose("docs", "tasks.md") + prose("README.md")
    assert f"cooked its {toy_env.DWELL_STEPS} steps" in text
    assert f"for {toy_env.FLASH_STEPS} frames" in text and f"for {toy_env.LABEL_STEPS} frames" in text
    assert "Eight tasks" in read("README.md") and len(toy_env.TASKS) == 8
    assert len(toy_env.FAMILIES) == 4


def test_the_default_recipe_is_the_default_config():
    cfg = tt.TrainConfig()
    text = prose("docs", "training_and_evaluation.md")
    assert cfg.n_demos == 200 and "200 expert demos per" in text
    assert cfg.steps == 1000 and "1,000 AdamW steps" in text
    assert cfg.batch_size == 64 and "batch 64" in text
    assert cfg.decay_start == 0.7 and "the last 30%" in text
    assert cfg.grad_clip == 1.0 and "clipping at 1.0" in text
    assert cfg.eval_episodes == 50 and "50 held-out seeds per task" in text
    assert cfg.demo_perturb == 0.05 and "5% of their steps" in text
    assert cfg.model_samples == 16 and "16 chunks drawn at t" in text
    assert cfg.context_pretrain_steps == 600 and "600 steps" in read("docs", "model.md")
    assert "1,000 steps, batch 64, 200 demos per task, 50 evaluation episodes" in prose("docs", "paper_tables.md")


def test_the_frame_size_and_control_rate_the_readme_names():
    text = prose("README.md")
    assert toy_env.DEFAULT_IMAGE_SIZE == 48 and "48 px frames" in text and "uint8 (48, 48, 3)" in text
    assert toy_env.CONTROL_DT == 0.1 and "10 Hz control" in text


def test_the_model_defaults_the_model_page_names():
    cfg = tt.TrainConfig().model
    text = prose("docs", "model.md")
    assert (cfg.flow_beta_alpha, cfg.flow_beta_beta) == (1.5, 1.0) and "Beta(1.5, 1)" in text
    assert cfg.num_inference_steps == 4 and "`euler_sample` (4 steps)" in text
    assert cfg.gate_init == 0.0 and "(alpha starts at 0)" in text
    assert cfg.history_k == 16 and "(K = 16)" in prose("README.md") + prose("docs", "paper_tables.md")


def kept_table(name: str, key=lambda cells: cells[0]) -> dict:
    """A benchmark's kept output under results/: per task (first column; ``key`` of a row's
    cells for another key), its named columns."""
    lines = [line.split() for line in read("results", name).split("```")[1].strip().splitlines()]
    head = next(i for i, cells in enumerate(lines) if cells and cells[0] == "task")
    cols = lines[head][1:]
    def number(cell):
        try:
            return float(cell)
        except ValueError:
            return cell  # an interval "lo-hi"
    return {key(cells): dict(zip(cols, map(number, cells[1:]))) for cells in lines[head + 1:]}


def test_what_docs_tasks_says_of_the_window_coverage_is_the_kept_output():
    """'last-4 cannot recover the held stretches of the lag-8 tasks, 16 consecutive frames can;
    on PickFlashedBlock the flash falls between the samples of 4-of-16 ... while 16 consecutive
    frames see it; on the bimanual tasks ... 8 frames reach the last frame before it'; and
    'every benchmark lag lies inside the window K = 16': 16 consecutive frames recover as much
    as the whole episode, while on MoveBlockToOppositeGrid at L = 20 16 frames recover 0.90 of
    the rows and 24 all of them (its coverage at L = 8-20, measured before its lag was chosen)."""
    cov = kept_table("window_coverage.md")
    assert set(cov) == {spec.name for spec in toy_env.TASKS.values()}
    for name, row in cov.items():
        assert row["L"] == next(s.benchmark_cue_lag for s in toy_env.TASKS.values() if s.name == name)
        assert row["frame"] == 0.0
    for name in ("MoveBlockOutAndBack", "CookAndReturn", "MoveBlockToOtherGrid", "MoveBlockToOppositeGrid",
                 "HandOverPillBottle", "HandOverRoller"):
        assert cov[name]["last4"] < 1.0 == cov[name]["last16"], name
    assert all(row["last16"] == row["full"] for row in cov.values())
    for name in ("HandOverPillBottle", "HandOverRoller"):
        assert cov[name]["last8"] == 1.0
    assert cov["PickFlashedBlock"]["4of16"] < 0.5 < cov["PickFlashedBlock"]["last16"]
    opposite = kept_table("window_coverage_opposite_grid.md", key=lambda cells: int(cells[1]))
    assert opposite[cov["MoveBlockToOppositeGrid"]["L"]]["last16"] == 1.0
    assert opposite[20]["last16"] == 0.90 and opposite[20]["last24"] == 1.0 == opposite[20]["full"]
    assert "16 frames recover 0.90 of the rows and 24 all of them" in prose("docs", "tasks.md")


def test_what_the_results_page_says_of_the_aliasing_ceiling_is_the_kept_output():
    """docs/results.md: frame-only 'succeeds about as often as an uncommitted expert does'
    (within the expert's 95% interval widened by the default run's own)."""
    import json
    ceiling = kept_table("aliasing_ceiling.md")
    assert set(ceiling) == {spec.name for spec in toy_env.TASKS.values()}
    with open(os.path.join(ROOT, "results", "default_job", "records.json")) as f:
        job = json.load(f)
    for r in job["records"]:
        if r["policy"] == "frame" and (r.get("history_ablation") or "none") == "none":
            name = r["task"].split("/")[1].removesuffix("-v0")
            lo, hi = r["success_ci"]
            assert lo <= ceiling[name]["success"] <= hi, name
