"""Tests of benchmarks/failure_traces.py: the cue lag reaches the traced env; bad input is refused."""
import pytest

from benchmarks import failure_traces as ft


def test_traced_episode_runs_the_task_at_the_given_cue_lag(monkeypatch):
    seen = {}

    def make_env(task_id, **kw):
        seen.update(kw, task=task_id)
        raise RuntimeError("stop here")

    monkeypatch.setattr(ft.toy_env, "make_env", make_env)
    with pytest.raises(RuntimeError, match="stop here"):
        ft.traced_episode(None, "IntentVLAMini/InspectLabelAndPlace-v0", 0, cue_lag=6)
    assert seen == {"task": "IntentVLAMini/InspectLabelAndPlace-v0", "cue_lag": 6}


@pytest.mark.parametrize("lag", ["-1", "101"])
def test_a_cue_lag_out_of_range_is_refused_with_what_is_accepted(capsys, lag):
    with pytest.raises(SystemExit):
        ft.main(["runs/none/intent", "--cue-lag", lag])
    assert (f"argument --cue-lag: '{lag}'; accepted: an integer in [0, 100] (0: each task's benchmark lag; "
            "1: no hold)") in capsys.readouterr().err
