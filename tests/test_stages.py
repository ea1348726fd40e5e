"""`pipeline.stages`: keys from config and input keys, done / owned / foreign, the records
written around a stage, a kill between an output and its record, one-line refusals."""

from __future__ import annotations

import hashlib
import json

import pytest

from pipeline.errors import FdInputError
from pipeline.stages import Stage, StageState, stage_key


def test_key_is_sha256_of_canonical_json_and_chains():
    cfg = {"b": [1, 2], "a": {"y": None, "x": "s"}}
    want = hashlib.sha256(b'{"a": {"x": "s", "y": null}, "b": [1, 2]}').hexdigest()
    assert stage_key(cfg) == want
    assert stage_key({"a": {"y": None, "x": "s"}, "b": (1, 2)}) == want  # order, tuple
    up1, up2 = Stage.of("up", {"seed": 0}), Stage.of("up", {"seed": 1})
    down = [Stage.of("down", {"k": 1, "input": u.key}) for u in (up1, up2)]
    assert down[0].key != down[1].key  # an upstream change changes the key below
    assert Stage.of("x", {"k": 1}, ready=False).key is None


def test_run_records_key_and_skips_when_done(tmp_path):
    out = tmp_path / "o.txt"
    s = Stage.of("s", {"k": 1}, [out])
    state = StageState(tmp_path / "state")
    calls = []

    def fn():
        calls.append(1)
        out.write_text("x")
        return {"rows": 3}

    assert state.run(s, fn) is True
    rec = json.loads((tmp_path / "state" / "s.json").read_text())
    assert rec == {"key": s.key, "config": {"k": 1}, "rows": 3}
    assert not (tmp_path / "state" / "s.running.json").exists()
    again = StageState(tmp_path / "state")  # a new process reads the record
    assert again.done(s) and again.run(s, fn) is False and calls == [1]
    out.unlink()  # an output gone: not done, owned, runs again
    assert not again.done(s) and again.owned(s) and again.foreign(s) is None
    assert again.run(s, fn) is True and calls == [1, 1]


def test_killed_between_output_and_record_is_owned_and_reruns(tmp_path):
    out = tmp_path / "o.txt"
    s = Stage.of("s", {"k": 1}, [out])
    state = StageState(tmp_path / "state")

    def killed():
        out.write_text("x")
        raise KeyboardInterrupt  # as a kill after the output's rename

    with pytest.raises(KeyboardInterrupt):
        state.run(s, killed)
    fresh = StageState(tmp_path / "state")
    assert out.exists() and not fresh.done(s)
    assert fresh.owned(s) and fresh.foreign(s) is None
    fresh.check([s], "W")  # no refusal: it was begun by this very config
    other = Stage.of("s", {"k": 2}, [out])
    assert fresh.foreign(other) == "s was run with other settings (k: 1 → 2)"


def test_foreign_outputs_refused_in_one_line(tmp_path):
    out = tmp_path / "o.txt"
    out.write_text("from an older fd")
    s = Stage.of("s", {"k": 1}, [out])
    state = StageState(tmp_path / "state")
    with pytest.raises(FdInputError) as exc:
        state.check([s], "W holds another run")
    msg = str(exc.value)
    assert msg == (f"W holds another run: {out} was written by a run that recorded no stage "
                   "key; give another --out or remove it")
    assert not (tmp_path / "state").exists()  # nothing written


def test_changed_setting_named_and_nested(tmp_path):
    out = tmp_path / "o.txt"
    state = StageState(tmp_path / "state")
    state.run(Stage.of("synth", {"scenes": 20, "world": {"seed": 0}}, [out]),
              lambda: out.write_text("x") and None)
    with pytest.raises(FdInputError, match=r"^W: synth was run with other settings "
                       r"\(scenes: 20 → 5\); give another --out or remove it$"):
        StageState(tmp_path / "state").check(
            [Stage.of("synth", {"scenes": 5, "world": {"seed": 1}}, [out])], "W")
    with pytest.raises(FdInputError, match=r"world\.seed: 0 → 1"):
        StageState(tmp_path / "state").check(
            [Stage.of("synth", {"scenes": 20, "world": {"seed": 1}}, [out])], "W")


def test_unreadable_record_is_redone_and_not_ready_refused(tmp_path):
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "s.json").write_text("{not json")
    (tmp_path / "state" / "t.json").write_text('["no", "key"]')
    state = StageState(tmp_path / "state")
    assert state.get("s") is None and state.get("t") is None
    with pytest.raises(FdInputError, match="a stage it reads is not done"):
        state.run(Stage.of("s", {}, ready=False), lambda: None)


def test_per_class_settings_follow_the_class_list():
    """`PerClass` has one field per class of `CLASSES` (the one class list), so a per-class
    setting is keyed by class; FutureDet's gates read it in `data.classes` order and a
    version-4 run record's gate pair migrates to it."""
    import dataclasses

    from futuredet.config import (
        Method,
        apply_overrides,
        config_from_json,
        config_to_json,
        make_config,
    )
    from futuredet.infer import class_gates
    from pipeline.classes import CLASSES, KS, PerClass
    from pipeline.schemas import ObjectClass

    assert tuple(f.name for f in dataclasses.fields(PerClass)) == CLASSES == ("car", "pedestrian")
    assert KS == (1, 5)
    cfg = apply_overrides(make_config(Method.FUTUREDET), ["decode.gate_m.pedestrian=0.5"])
    assert cfg.decode.gate_m == PerClass(car=2.0, pedestrian=0.5)
    ped_first = apply_overrides(cfg, ["data.classes=pedestrian,car"])
    assert ped_first.data.classes == (ObjectClass.PEDESTRIAN, ObjectClass.CAR)
    assert class_gates(ped_first).tolist() == [0.5, 2.0]
    old = config_to_json(cfg)
    old["config_version"] = 4
    old["decode"] = {k: v for k, v in old["decode"].items() if k != "gate_m"} | \
        {"gate_car_m": 3.0, "gate_pedestrian_m": 0.25}
    assert config_from_json(old).decode.gate_m == PerClass(car=3.0, pedestrian=0.25)
    with pytest.raises(FdInputError, match="decode.gate_m.car and decode.gate_m.pedestrian"):
        apply_overrides(cfg, ["decode.gate_m.car=0"])


@pytest.mark.parametrize("rank", ["1", "3"])
def test_only_rank_0_of_a_torchrun_group_writes_records(tmp_path, monkeypatch, rank):
    """Every rank runs the stage; only rank 0 (or a process outside torchrun) records it."""
    out = tmp_path / "o.txt"
    stage = Stage.of("train-x", {"a": 1}, [out])
    calls = []

    def fn():
        calls.append(1)
        out.write_text("x")
        return {"steps": 2}

    monkeypatch.setenv("RANK", rank)
    assert StageState(tmp_path / "state").run(stage, fn) is True
    assert calls == [1] and not (tmp_path / "state").exists()
    monkeypatch.setenv("RANK", "0")
    state = StageState(tmp_path / "state")
    assert state.run(stage, fn) is True and calls == [1, 1]
    assert state.get("train-x")["steps"] == 2 and state.done(stage)
    monkeypatch.delenv("RANK")
    assert StageState(tmp_path / "state").run(stage, fn) is False and calls == [1, 1]
