"""Tests of the toy tasks: gymnasium conformance, determinism, real aliasing, the experts,
robustness under random and extreme actions, and the demo file format."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import toy_env

TASK_IDS = list(toy_env.TASKS)
# Two frames count as "the same" if no pixel channel differs by more than this (0..255).
# Layouts are built so that carries in both directions visit the same positions, so aliased
# frames differ only by float rounding: measured worst case over 10 seeds, 1.
ALIAS_TOL = 1.0


def _images(records):
    return np.stack([r["obs"]["image"] for r in records]).astype(np.float32)


def _min_pixel_distance(a, b):
    """For each frame in a, the largest pixel difference to its closest frame in b."""
    return np.abs(a[:, None] - b[None]).max(axis=(2, 3, 4)).min(axis=1)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_check_env_passes_without_warnings(task_id):
    env = gym.make(task_id).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=False)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_registered_with_step_limit_and_info_keys(task_id):
    env = gym.make(task_id)
    assert env.unwrapped.max_episode_steps == toy_env.TASKS[task_id].max_episode_steps
    obs, info = env.reset(seed=1)
    for _ in range(3):
        for key in ("intent", "num_intents", "ambiguous", "phase", "is_success"):
            assert key in info
        assert set(obs) == {"image", "proprio"}
        assert obs["image"].shape == (48, 48, 3) and obs["image"].dtype == np.uint8
        # x, y, gripper per gripper: no velocity, no counter
        assert obs["proprio"].shape == (3 * toy_env.TASKS[task_id].n_grippers,)
        obs, _, _, _, info = env.step(env.action_space.sample())


def test_unknown_task_and_bad_arguments_are_clear():
    with pytest.raises(ValueError, match="unknown task 'Nope'.*accepted"):
        toy_env.resolve_task("Nope")
    with pytest.raises(ValueError, match="image_size=8.*accepted"):
        toy_env.make_env("CookAndReturn", image_size=8)
    env = toy_env.make_env("CookAndReturn")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"nan.*not finite"):
        env.step(np.array([np.nan, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"inf.*not finite"):
        env.step(np.array([0.0, np.inf, 1.0]))
    with pytest.raises(ValueError, match=r"shape \(2,\).*accepted: \(3,\)"):
        env.step(np.zeros(2))


def test_render_returns_a_larger_picture():
    env = toy_env.make_env("MoveBlockOutAndBack", render_mode="rgb_array", render_size=144)
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (144, 144, 3) and frame.dtype == np.uint8
    # The same scene as the observation: averaged down 3x, it matches the 48 px frame.
    small = frame.reshape(48, 3, 48, 3, 3).astype(np.float32).mean(axis=(1, 3))
    assert np.abs(small - obs["image"]).mean() < 3.0
    assert frame.std() > 10  # not blank


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_same_seed_same_demos_different_seed_different_layout(task_id):
    a = toy_env.collect_demos(task_id, 3, seed=5)
    b = toy_env.collect_demos(task_id, 3, seed=5)
    c = toy_env.collect_demos(task_id, 3, seed=6)
    for key in toy_env.DEMO_ARRAYS:
        assert a[key].tobytes() == b[key].tobytes(), key
    # Place centres live in geometry[4:12]; another seed gives other layouts.
    assert not np.allclose(a.geometry[0, 4:], c.geometry[0, 4:])


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_expert_succeeds_on_99_percent_of_200_episodes(task_id):
    wins = sum(toy_env.run_expert_episode(task_id, s)[1] for s in toy_env.episode_seeds(0, 200))
    assert wins >= 198


@pytest.mark.parametrize("task", ["MoveBlockOutAndBack", "CookAndReturn"])
def test_back_and_forth_alias_is_real(task):
    """Within one episode, every frame of the outbound carry has a frame of the return carry
    that looks the same (and the proprio agrees), although the intents differ."""
    for seed in range(4):
        records, _ = toy_env.run_expert_episode(task, seed)
        amb = [r for r in records if r["info"]["ambiguous"]]
        out = [r for r in amb if r["info"]["intent"] == 0]
        back = [r for r in amb if r["info"]["intent"] == 1]
        assert len(out) >= 10 and len(back) >= 10
        assert _min_pixel_distance(_images(out), _images(back)).max() <= ALIAS_TOL
        p_out = np.stack([r["obs"]["proprio"] for r in out])
        p_back = np.stack([r["obs"]["proprio"] for r in back])
        gap = np.abs(p_out[:, None] - p_back[None]).max(axis=2).min(axis=1)
        assert gap.max() <= 1e-5


@pytest.mark.parametrize("task,n_places", [("MoveBlockToOtherGrid", 2),
                                           ("MoveBlockToOppositeGrid", 4)])
def test_crossing_path_alias_is_real(task, n_places):
    """Same layout, two sources: every carried frame from source k has a same-looking frame
    (pixels and proprio) from the source on the same line, heading the other way; for four
    grids, the carries of all four sources meet at the centre in same-looking frames (M = 4)."""
    for seed in range(3):
        runs = [toy_env.run_expert_episode(task, seed, options={"start_place": k})[0]
                for k in range(n_places)]
        carried = [[r for r in run if r["info"]["ambiguous"]] for run in runs]
        intents = [{r["info"]["intent"] for r in c} for c in carried]
        assert all(len(i) == 1 for i in intents) and len(set.union(*intents)) == n_places
        for k in range(n_places):
            partner = n_places - 1 - k  # the other end of the same line
            a, b = _images(carried[k]), _images(carried[partner])
            dist = np.abs(a[:, None] - b[None]).max(axis=(2, 3, 4))  # as _min_pixel_distance, kept whole
            assert dist.min(axis=1).max() <= ALIAS_TOL
            # and the proprio of each frame's same-looking partner frame is the same too
            nearest = dist.argmin(axis=1)
            p_k = np.stack([r["obs"]["proprio"] for r in carried[k]])
            p_partner = np.stack([r["obs"]["proprio"] for r in carried[partner]])[nearest]
            assert np.abs(p_k - p_partner).max() <= 1e-5
        if n_places == 4:
            # every frame labelled 4-way has a same-looking frame in each of the other runs
            centre = [np.stack([r["obs"]["image"] for r in c if r["info"]["num_intents"] == 4])
                      .astype(np.float32) for c in carried]
            assert all(len(c) > 0 for c in centre)
            for i in range(4):
                for j in range(4):
                    if i != j:
                        d = _min_pixel_distance(centre[i], _images(carried[j]))
                        assert d.max() <= ALIAS_TOL


MULTI_GOAL = [t for t, s in toy_env.TASKS.items() if s.family == "multi_goal"]


def _cue_pixels(image):
    """Pixels drawn in the cue's colour (within 40 levels per channel)."""
    return int((np.abs(image.astype(np.float32) - toy_env.CUE_RGB).max(axis=-1) < 40).sum())


@pytest.mark.parametrize("task_id", MULTI_GOAL)
def test_multi_goal_alias_is_real_and_nothing_keeps_the_cue(task_id):
    """One layout, every intent: the cue shows for ``cue_steps`` frames (fewer than 4 for the
    flash, so a stride-4 sampling can step over it), from CUE_START on; every window frame of
    one intent is bit-identical to the same step of every other intent (proprio too); after
    the cue no frame shows its colour, and the frames of the intents stay identical until the
    expert acts on the cue (the benchmark lag's wait included)."""
    env_cls = toy_env.ENV_CLASSES[toy_env.TASKS[task_id].name]
    if task_id.endswith("PickFlashedBlock-v0"):
        assert env_cls.cue_steps < 4
    lag = toy_env.TASKS[task_id].benchmark_cue_lag
    for seed in range(3):
        runs = [toy_env.run_expert_episode(task_id, seed, options=o, cue_lag=lag)[0]
                for o in toy_env.intent_options(task_id)]
        for run in runs:
            shows = [t for t, r in enumerate(run) if _cue_pixels(r["obs"]["image"]) > 0]
            assert shows == list(range(toy_env.CUE_START, toy_env.CUE_START + env_cls.cue_steps))
        waits = [[t for t, r in enumerate(run) if r["info"]["ambiguous"]] for run in runs]
        assert all(w == waits[0] for w in waits)  # the same steps, whatever the intent
        assert waits[0] == [0] + list(range(toy_env.CUE_START + env_cls.cue_steps,
                                            toy_env.CUE_START + env_cls.cue_steps + lag))
        for t in waits[0]:
            for run in runs[1:]:
                assert run[t]["obs"]["image"].tobytes() == runs[0][t]["obs"]["image"].tobytes()
                assert run[t]["obs"]["proprio"].tobytes() == runs[0][t]["obs"]["proprio"].tobytes()
        assert len({r[waits[0][-1]]["info"]["destination"] for r in runs}) == len(runs)


def test_cook_dwell_frames_are_identical_and_marked():
    """While the item cooks, the frames do not change: waiting (intent 0) and taking it back
    (intent 1, after DWELL_STEPS) look the same, and all are marked ambiguous."""
    records, _ = toy_env.run_expert_episode("CookAndReturn", 2)
    dwell = [r for r in records if r["info"]["phase"] == 2]
    d = toy_env.DWELL_STEPS
    assert len(dwell) == d  # it rests d steps: d - 1 waiting frames, then the grasp frame
    imgs = _images(dwell)
    assert np.abs(imgs - imgs[0]).max() <= ALIAS_TOL
    assert [r["info"]["intent"] for r in dwell] == [0] * (d - 1) + [1]
    assert all(r["info"]["ambiguous"] and r["info"]["num_intents"] == 2 for r in dwell)


def test_start_place_only_for_crossing_tasks():
    env = toy_env.make_env("MoveBlockOutAndBack")
    with pytest.raises(ValueError, match="reset options 'start_place' on MoveBlockOutAndBack; accepted: None"):
        env.reset(seed=0, options={"start_place": 1})
    with pytest.raises(ValueError, match=r"'start_place' on InspectLabelAndPlace; accepted: \{'label'"):
        toy_env.make_env("InspectLabelAndPlace").reset(seed=0, options={"start_place": 1})


def test_a_flashed_block_set_back_on_its_pad_is_the_row_centre_in_the_geometry():
    """PickFlashedBlock: wherever the flashed block stands on its pad as drawn (untouched, or
    dropped back there: perturbed demos do), the three blocks look alike and the geometry's
    object is the row's centre; off its pad by more than half a pixel, it is its position."""
    env = toy_env.make_env("PickFlashedBlock").unwrapped
    env.reset(seed=0)
    centre = env.places[:3].mean(axis=0)
    assert np.allclose(env.geometry()[2:4], centre)
    pad = env.places[env.start_place]
    for offset, expected in ((0.01, centre), (0.05, pad + 0.05)):
        env.obj.position = tuple(pad + offset)
        assert not env.holding and np.allclose(env.geometry()[2:4], expected, atol=1e-6), offset


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_the_geometry_target_is_a_function_of_the_frame(task_id):
    """The geometry pretrainings' target says nothing the frame does not show: in one layout,
    frames that are bit-identical across the runs of every intent (the ambiguity windows) have
    the same geometry vector, to well within a pixel."""
    lag = toy_env.TASKS[task_id].benchmark_cue_lag
    for seed in range(3):
        runs = [toy_env.run_expert_episode(task_id, seed, options=o, cue_lag=lag)[0]
                for o in toy_env.intent_options(task_id)]
        by_frame: dict[bytes, list] = {}
        for r in (r for run in runs for r in run):
            by_frame.setdefault(r["obs"]["image"].tobytes(), []).append(r["geometry"])
        alike = [g for g in by_frame.values() if len(g) > 1]
        assert alike  # every task has identical frames in a layout (its windows)
        for geometry in alike:
            assert all(np.abs(g - geometry[0]).max() < 1e-3 for g in geometry[1:]), (seed, geometry)  # a pixel: 0.04


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_outside_windows_nearest_neighbour_has_the_same_intent(task_id):
    """The issue's retrieval check: a frame's nearest neighbour in pixel space (any other
    frame of 12 episodes) has the same intent >= 90% of the time outside the windows. That
    neighbour is mostly the next or previous frame, so this alone shows little; the contrast
    inside back-and-forth windows (the neighbour is the other leg's identical frame) and the
    same-layout test below carry the weight."""
    demos = toy_env.collect_demos(task_id, 12, seed=3)
    x = demos.images.reshape(len(demos), -1).astype(np.float32)
    sq = (x * x).sum(1)
    d = sq[:, None] + sq[None] - 2 * x @ x.T
    np.fill_diagonal(d, np.inf)
    same = demos.intent[d.argmin(1)] == demos.intent
    assert same[~demos.ambiguous].mean() >= 0.9
    if toy_env.TASKS[task_id].family == "back_and_forth":
        assert same[demos.ambiguous].mean() <= 0.75


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_outside_windows_no_other_intent_looks_the_same(task_id):
    """In one layout, no frame outside the ambiguity windows has a same-looking frame of
    another intent (the runs of every intent of the layout: ``toy_env.intent_options``)."""
    for seed in range(3):
        runs = [toy_env.run_expert_episode(task_id, seed, options=options)[0]
                for options in toy_env.intent_options(task_id)]
        records = [r for run in runs for r in run]
        imgs = _images(records)
        intents = np.array([r["info"]["intent"] for r in records])
        outside = np.array([not r["info"]["ambiguous"] for r in records])
        for i in np.flatnonzero(outside):
            other = intents != intents[i]
            if other.any():
                assert _min_pixel_distance(imgs[i:i + 1], imgs[other])[0] > ALIAS_TOL


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_chunk_intent_reads_real_expert_chunks(task_id):
    """The expert's own 8-step chunks, from every window frame whose intent does not change
    within the chunk, are read as the episode's intent; a chunk carrying the object toward
    another intent's destination is read as that intent."""
    h = 8
    records, _ = toy_env.run_expert_episode(task_id, 7)
    env = toy_env.make_env(task_id).unwrapped
    env.reset(seed=7)
    actions = np.stack([r["action"] for r in records])
    intents = [r["info"]["intent"] for r in records]
    checked = 0
    for t, rec in enumerate(records):
        window = intents[t:t + h]
        if rec["info"]["ambiguous"] and len(window) == h and len(set(window)) == 1:
            assert env.chunk_intent(actions[t:t + h]) == intents[t], t
            checked += 1
            if env.holding and env.n_grippers == 1:
                dest = env.intent_destinations()
                for other in range(len(dest)):
                    agent = np.array(env.agent.position)
                    if other != intents[t] and np.hypot(*(agent - dest[other])) > 0.1:
                        fake = np.tile(np.r_[dest[other], 1.0], (h, 1))
                        assert env.chunk_intent(fake) == other
        env.step(rec["action"])
    # multi-goal windows at cue lag 1: the frame before the cue and the decision frame;
    # bimanual ones: the handoff frame
    assert checked >= {"multi_goal": 2, "bimanual": 1}.get(toy_env.TASKS[task_id].family, 5)


def test_chunk_intent_events():
    env = toy_env.make_env("MoveBlockOutAndBack").unwrapped
    env.reset(seed=0)
    a, b = env.places
    # not holding, the gripper over nothing: no heading
    assert env.chunk_intent(np.tile(np.r_[np.array(env.agent.position), -1.0], (8, 1))) == -1
    while not env.holding:
        env.step(toy_env.expert_action(env))
    # a chunk that carries to B and releases there is the outbound intent, even if the chunk
    # then turns back toward A (the first decisive event counts)
    to_b = [np.r_[b, 1.0]] * 30 + [np.r_[b, -1.0]] + [np.r_[a, 1.0]] * 3
    assert env.chunk_intent(np.stack(to_b)) == 0
    # releasing mid-way puts the block on no destination
    assert env.chunk_intent(np.stack([np.r_[b, 1.0]] * 7 + [np.r_[b, -1.0]])) == -1


def test_a_gripper_closed_early_grasps_on_arrival_and_nothing_else():
    env = toy_env.make_env("MoveBlockToOtherGrid").unwrapped
    env.reset(seed=0)
    obj = np.array(env.obj.position)
    # park the open gripper 4 steps away from the object
    start = obj + np.array([4 * toy_env.MAX_SPEED, 0.0])
    while np.hypot(*(np.array(env.agent.position) - start)) > 1e-6:
        env.step(np.r_[start, -1.0])
    env.step(np.r_[start, 1.0])  # closing over nothing holds nothing
    assert env.gripper_closed and not env.holding
    # the chunk model and the env agree: heading on, closed, it grasps and carries
    dest = env.intent_destinations()[env.current_intent()]
    chunk = np.stack([np.r_[obj, 1.0]] * 5 + [np.r_[dest, 1.0]] * 3)
    assert env.chunk_intent(chunk) == env.current_intent()
    for a in chunk[:5]:
        env.step(a)
    assert env.holding
    env.step(np.r_[obj, -1.0])  # opening releases
    assert not env.holding and not env.gripper_closed


def test_chunk_intent_at_the_four_way_centre_and_in_the_dwell():
    env = toy_env.make_env("MoveBlockToOppositeGrid").unwrapped
    env.reset(seed=1)
    while env._alias_count() != 4:
        env.step(toy_env.expert_action(env))
    for k, place in enumerate(env.intent_destinations()):
        assert env.chunk_intent(np.tile(np.r_[place, 1.0], (8, 1))) == k

    env = toy_env.make_env("CookAndReturn").unwrapped
    env.reset(seed=1)
    while not env._on_skillet():
        env.step(toy_env.expert_action(env))
    here = np.array(env.agent.position)
    plate = env.places[0]
    wait = np.tile(np.r_[here, -1.0], (8, 1))
    take_back = np.stack([np.r_[here, 1.0]] + [np.r_[plate, 1.0]] * 7)
    assert env.chunk_intent(wait) == 0  # leave it cooking
    assert env.chunk_intent(take_back) == 1


def test_fuzz_random_and_extreme_actions():
    """10^5 steps of random, extreme and gripper-toggling actions across all tasks: no error,
    no NaN, every object stays on the table."""
    rng = np.random.default_rng(0)
    steps = 0
    per_task = -(-10**5 // len(TASK_IDS))
    for task_id in TASK_IDS:
        env = toy_env.make_env(task_id)
        env.reset(seed=int(rng.integers(1 << 30)))
        n = toy_env.TASKS[task_id].n_grippers
        for i in range(per_task):
            kind = i % 4
            if kind == 0:
                a = rng.uniform(-1, 1, 3 * n)
            elif kind == 1:
                a = rng.choice([-1e6, -1.0, 1.0, 1e6], size=3 * n)
            elif kind == 2:
                a = rng.normal(0, 5, 3 * n)
            else:  # every gripper heads for the object, toggling its grip
                u = env.unwrapped
                a = np.concatenate([np.r_[np.array(u.obj.position) + rng.normal(0, 0.05, 2),
                                          rng.choice([-1, 1])] for _ in range(n)])
            obs, _, term, trunc, _ = env.step(a)
            u = env.unwrapped
            assert np.isfinite(obs["proprio"]).all()
            if n == 2:  # each gripper stays on its own half
                assert u.agents[0].position.x <= 0.0 <= u.agents[1].position.x
            for body in (*u.agents, u.obj):
                assert np.all(np.abs(np.array(body.position)) <= 1.0), body.position
            steps += 1
            if term or trunc:
                env.reset(seed=int(rng.integers(1 << 30)))
    assert steps == per_task * len(TASK_IDS) >= 10**5


def test_demo_file_round_trip_and_errors(tmp_path):
    demos = toy_env.collect_demos("MoveBlockToOtherGrid", 2, seed=0, image_size=32)
    path = tmp_path / "d.npz"
    demos.save(path)
    back = toy_env.Demos.load(path)
    assert back.task_id == demos.task_id and back.instruction == demos.instruction
    for key in toy_env.DEMO_ARRAYS:
        np.testing.assert_array_equal(back[key], demos[key])
    # collect_demos with a path reuses a matching file, and makes a stale one again
    again = toy_env.collect_demos("MoveBlockToOtherGrid", 2, seed=0, image_size=32, path=path)
    assert again.images.tobytes() == demos.images.tobytes()
    stale = toy_env.Demos(**{**vars(demos), "cache_key": "old", "images": demos.images * 0})
    stale.save(path)
    fresh = toy_env.collect_demos("MoveBlockToOtherGrid", 2, seed=0, image_size=32, path=path)
    assert fresh.images.tobytes() == demos.images.tobytes()
    assert toy_env.Demos.load(path).cache_key == demos.cache_key

    fields = {k: getattr(demos, k) for k in toy_env.DEMO_ARRAYS}
    meta = dict(task_id=demos.task_id, instruction=demos.instruction, image_size=32, seed=0,
                cache_key=demos.cache_key)
    np.savez(tmp_path / "v0.npz", format_version=0, **meta, **fields)
    with pytest.raises(ValueError, match=f"format version 0; accepted: {toy_env.DEMO_FORMAT_VERSION}"):
        toy_env.Demos.load(tmp_path / "v0.npz")
    bad = dict(fields, images=fields["images"][:-1])
    np.savez(tmp_path / "shape.npz", format_version=toy_env.DEMO_FORMAT_VERSION, **meta, **bad)
    with pytest.raises(ValueError, match="field 'images' has shape"):
        toy_env.Demos.load(tmp_path / "shape.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a demo file"):
        toy_env.Demos.load(tmp_path / "junk.npz")


def test_filmstrip_command_writes_a_png(tmp_path):
    out = tmp_path / "strip.png"
    toy_env.main(["--task", "MoveBlockToOtherGrid", "--out", str(out), "--size", "48"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_perturbed_demos_record_the_expert_and_stay_reproducible():
    """With demo noise the executed actions differ from the labels, the labels are still the
    expert's action at each visited state, the episodes still succeed, and a seed fixes it."""
    records, success = toy_env.run_expert_episode("MoveBlockOutAndBack", 3, perturb=0.3)
    clean, _ = toy_env.run_expert_episode("MoveBlockOutAndBack", 3)
    assert success and len(records) != len(clean)
    env = toy_env.make_env("MoveBlockOutAndBack").unwrapped
    env.reset(seed=3)
    noise = np.random.default_rng(3)
    for rec in records:
        np.testing.assert_array_equal(rec["action"], toy_env.expert_action(env))
        executed = rec["action"]
        if noise.random() < 0.3:
            executed = toy_env.perturbed_action(rec["action"], noise)
        env.step(executed)
    a = toy_env.collect_demos("MoveBlockOutAndBack", 2, seed=1, perturb=0.2)
    b = toy_env.collect_demos("MoveBlockOutAndBack", 2, seed=1, perturb=0.2)
    assert a.actions.tobytes() == b.actions.tobytes() and a.cache_key != \
        toy_env.collect_demos("MoveBlockOutAndBack", 2, seed=1).cache_key
    with pytest.raises(ValueError, match="perturb=1.0; accepted"):
        toy_env.run_expert_episode("MoveBlockOutAndBack", 0, perturb=1.0)


def test_expert_pauses_on_the_far_pad_and_geometry_shows_the_gripper():
    # The expert leaves the block it set down on B for EXPERT_PAUSE_STEPS steps (the release
    # included) before it grasps it again: the grip command reads closed, then that many open
    # steps, then closed again; the geometry target's last entry is the gripper's state.
    records, success = toy_env.run_expert_episode("MoveBlockOutAndBack", 3)
    assert success
    grip = "".join("1" if r["action"][2] > 0 else "0" for r in records)
    first_close = grip.index("1")
    assert "1" + "0" * toy_env.EXPERT_PAUSE_STEPS + "1" in grip[first_close:]
    assert "1" + "0" * (toy_env.EXPERT_PAUSE_STEPS + 1) not in grip[first_close:]
    for r in records:
        assert r["geometry"].shape == (toy_env.GEOMETRY_DIM,)
        assert r["geometry"][12] == r["obs"]["proprio"][2]


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_destination_id_names_the_visible_place_the_intent_heads_for(task_id):
    """info["destination"] indexes the places sorted by (x, y) (the order the frame and the
    geometry target show), so the oracle's intent is grounded in the frame; info["intent"] on a
    back-and-forth task is relative to a start the frame does not show."""
    env = toy_env.make_env(task_id)
    _, info = env.reset(seed=4)
    u = env.unwrapped
    order = np.lexsort((u.places[:, 1], u.places[:, 0]))
    seen = set()
    for _ in range(toy_env.TASKS[task_id].max_episode_steps):
        np.testing.assert_array_equal(u.places[order][info["destination"]], u.next_destination())
        seen.add((info["intent"], info["destination"]))
        _, _, terminated, truncated, info = env.step(toy_env.expert_action(env))
        if terminated or truncated:
            break
    if toy_env.TASKS[task_id].family == "back_and_forth":
        assert len(seen) == 2  # out and back head for the two places


def test_no_task_has_more_places_than_the_model_has_intent_ids():
    """The oracle's intent ids are place ids (info["destination"]), so no task may have more
    places than train_toy's model has intent ids."""
    import train_toy
    limit = train_toy.toy_model_config().num_intents
    for task_id in TASK_IDS:
        env = toy_env.make_env(task_id)
        env.reset(seed=0)
        assert len(env.unwrapped.places) <= limit, task_id


BIMANUAL = [t for t, s in toy_env.TASKS.items() if s.family == "bimanual"]


@pytest.mark.parametrize("task_id", BIMANUAL)
@pytest.mark.parametrize("lag", [1, 8])
def test_bimanual_handoff_frames_are_bit_identical_for_both_directions(task_id, lag):
    """One layout, both directions: the handoff wait starts at the same step and lasts
    ``cue_lag`` frames; those frames are bit-identical (pixels and proprio), the only window
    frames, and the frame before them differs; both directions succeed."""
    for seed in range(3):
        runs = []
        for options in toy_env.intent_options(task_id):
            records, success = toy_env.run_expert_episode(task_id, seed, options=options, cue_lag=lag)
            assert success
            runs.append(records)
        waits = [[t for t, r in enumerate(run) if r["info"]["ambiguous"]] for run in runs]
        assert waits[0] == waits[1] and len(waits[0]) == lag
        assert waits[0] == list(range(waits[0][0], waits[0][0] + lag))
        a, b = runs
        for t in waits[0]:
            assert a[t]["obs"]["image"].tobytes() == b[t]["obs"]["image"].tobytes()
            assert a[t]["obs"]["proprio"].tobytes() == b[t]["obs"]["proprio"].tobytes()
            assert a[t]["info"]["destination"] != b[t]["info"]["destination"]
        before = waits[0][0] - 1
        assert np.abs(_images(a[before:before + 1]) - _images(b[before:before + 1])).max() > ALIAS_TOL


@pytest.mark.parametrize("task_id", BIMANUAL)
def test_bimanual_chunk_intent_at_the_handoff(task_id):
    """At the handoff frame the expert's chunk of each direction is read as that direction,
    and the mirror-image chunk (the other gripper acting) as the other direction."""
    for direction in (0, 1):
        env = toy_env.make_env(task_id).unwrapped
        env.reset(seed=2, options={"direction": direction})
        while not env._info()["ambiguous"]:
            env.step(toy_env.expert_action(env))
        probe = toy_env.make_env(task_id).unwrapped
        probe.reset(seed=2, options={"direction": direction})
        chunk = []
        for _ in range(env.max_episode_steps):  # the expert's next 8 actions, on a copy
            if len(chunk) == 8 or probe._info()["is_success"]:
                break
            while probe.elapsed < env.elapsed:
                probe.step(toy_env.expert_action(probe))
            chunk.append(toy_env.expert_action(probe))
            probe.step(chunk[-1])
        chunk = np.stack(chunk)
        assert env.chunk_intent(chunk) == direction
        mirror = chunk[:, [3, 4, 5, 0, 1, 2]] * np.array([-1, 1, 1, -1, 1, 1])
        assert env.chunk_intent(mirror) == 1 - direction


def test_bimanual_bad_input_is_clear():
    env = toy_env.make_env("HandOverRoller")
    with pytest.raises(ValueError, match="direction=2; accepted: 0 .left to right. or 1"):
        env.reset(seed=0, options={"direction": 2})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3,\).*accepted: \(6,\) = \[left_x"):
        env.step(np.zeros(3))


@pytest.mark.parametrize("task_id", MULTI_GOAL + BIMANUAL)
def test_a_policy_drifting_in_the_wait_counts_as_aliased_only_in_evaluation(task_id):
    """The expert's demos mark only the exact waiting pose; closed-loop evaluation
    (``closed_loop_windows=True``) also counts a gripper drifted less than half a control step
    from it, and not one a whole step out."""
    spec = toy_env.TASKS[task_id]
    for closed_loop, drifts in ((False, {0.0: True, 0.02: False}),
                                (True, {0.0: True, 0.02: True, 0.03: True, toy_env.MAX_SPEED: False})):
        for drift, aliased in drifts.items():
            env = toy_env.make_env(task_id, cue_lag=8, closed_loop_windows=closed_loop).unwrapped
            env.reset(seed=3)
            while not env._in_hold():  # the expert's wait, after the cue (multi-goal) or the handover
                env.step(toy_env.expert_action(env))
            for body in env.agents:  # every gripper (and what it holds) drifts the same way
                body.position = tuple(np.array(body.position) + [drift, 0.0])
            if getattr(env, "holding", False) and env.n_grippers == 1:
                env.obj.position = tuple(np.array(env.obj.position) + [drift, 0.0])
            info = env._info()
            assert info["ambiguous"] is aliased, (closed_loop, drift)
            assert info["num_intents"] == (spec.num_intents if aliased else 1)


@pytest.mark.parametrize("task_id", MULTI_GOAL)
def test_closed_loop_windows_of_multi_goal_tasks_start_after_the_cue(task_id):
    """Before the cue every frame is the same (the demos mark it), but a chunk planned there
    and one planned after the cue differ by what the cue told: evaluation leaves it out."""
    for closed_loop in (False, True):
        env = toy_env.make_env(task_id, cue_lag=8, closed_loop_windows=closed_loop)
        _, info = env.reset(seed=3)
        assert info["ambiguous"] is not closed_loop


def test_closed_loop_windows_must_be_a_bool():
    for bad in (0, 1, "yes", None):
        with pytest.raises(ValueError, match=r"closed_loop_windows=.*; accepted: True or False"):
            toy_env.make_env("PickFlashedBlock", closed_loop_windows=bad)


# ----------------------------------------------------------------------------- adding a task
@pytest.fixture
def two_pad_task():
    """A task of the test's own, added as every task is: one class. It is made known while the
    test runs and forgotten after it, so the other tests see toy_env.TASKS as it was."""
    tasks, families = list(toy_env.TASKS), toy_env.FAMILIES

    class MoveBlockToPadEnv(toy_env.AliasedTableEnv):
        """The block starts on the left pad and must go to the right one (one intent)."""

        task = toy_env.TaskSpec("MoveBlockToPad", "single_goal", "move the block to the right pad", 1,
                                ("reach", "carry", "placed"), 60, benchmark_cue_lag=1, holds=0)

        def _sample_layout(self, rng):
            return np.array([[-0.5, 0.0], [0.5, 0.0]]) + rng.uniform(-0.1, 0.1, size=2), 0

        def _is_success(self):
            return bool(self.rested_on[1] > 0)

        def current_intent(self):
            return 0

        def intent_destinations(self):
            return self.places[[1]]

        def _phase(self):
            return 2 if self.rested_on[1] > 0 else int(self.holding)

    yield "IntentVLAMini/MoveBlockToPad-v0"
    toy_env.unregister_task("MoveBlockToPad")
    assert list(toy_env.TASKS) == tasks and toy_env.FAMILIES == families
    assert "MoveBlockToPad" not in toy_env.ENV_CLASSES
    assert "IntentVLAMini/MoveBlockToPad-v0" not in gym.registry


def test_a_task_is_added_by_one_class(two_pad_task):
    assert toy_env.resolve_task("MoveBlockToPad") == two_pad_task
    assert "single_goal" in toy_env.FAMILIES
    env = gym.make(two_pad_task).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=False)
    assert toy_env.intent_options(two_pad_task) == [None]
    records, success = toy_env.run_expert_episode("MoveBlockToPad", 3)
    assert success and [r["info"]["phase"] for r in records][-1] == 1
    demos = toy_env.collect_demos("MoveBlockToPad", 3, seed=1, image_size=32)
    assert demos.n_episodes == 3 and demos.instruction == "move the block to the right pad"
    assert demos.actions.shape == (len(demos), 3) and not demos.ambiguous.any()


def test_a_second_class_for_a_known_task_or_one_without_a_spec_is_refused():
    spec = toy_env.TASKS[toy_env.resolve_task("CookAndReturn")]
    tasks = list(toy_env.TASKS)
    with pytest.raises(ValueError, match="declares task 'CookAndReturn', which CookAndReturnEnv already"):
        type("CookAgainEnv", (toy_env.AliasedTableEnv,), {"task": spec})
    with pytest.raises(TypeError, match=r"NoSpecEnv.task = 'CookAndReturn'; accepted: a TaskSpec"):
        type("NoSpecEnv", (toy_env.AliasedTableEnv,), {"task": "CookAndReturn"})
    assert list(toy_env.TASKS) == tasks
    with pytest.raises(TypeError, match="_BackAndForthEnv declares no task"):
        toy_env._BackAndForthEnv()
