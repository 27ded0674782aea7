import pytest

from eval.stages import Stages, key_hash


def test_a_stage_with_unchanged_inputs_is_skipped(tmp_path):
    calls = []
    out = tmp_path / "out.txt"

    def work():
        calls.append(1)
        out.write_text("x")

    stages = Stages(tmp_path, log=lambda _: None)
    assert stages.run("make", {"a": 1}, [out], work) is True
    assert stages.run("make", {"a": 1}, [out], work) is False
    assert stages.run("make", {"a": 2}, [out], work) is True       # a changed input reruns
    out.unlink()
    assert stages.run("make", {"a": 2}, [out], work) is True       # a lost output reruns
    assert Stages(tmp_path, force=True, log=lambda _: None).run("make", {"a": 2}, [out], work) is True
    assert len(calls) == 4


def test_done_says_what_run_would_skip(tmp_path):
    out = tmp_path / "out.txt"
    stages = Stages(tmp_path, log=lambda _: None)
    assert not stages.done("make", {"a": 1}, [out])                  # never ran
    stages.run("make", {"a": 1}, [out], lambda: out.write_text("x"))
    assert stages.done("make", {"a": 1}, [out])
    assert not stages.done("make", {"a": 2}, [out])                  # another key
    assert not stages.done("make", {"a": 1}, [out, tmp_path / "lost"])
    assert not Stages(tmp_path, force=True, log=lambda _: None).done("make", {"a": 1}, [out])
    assert stages.run("make", {"a": 1}, [out], lambda: None) is False and stages.skipped == ["make"]


def test_an_interrupted_stage_runs_again(tmp_path):
    out = tmp_path / "out.txt"

    def broken():
        out.write_text("half")
        raise KeyboardInterrupt

    stages = Stages(tmp_path, log=lambda _: None)
    with pytest.raises(KeyboardInterrupt):
        stages.run("make", {}, [out], broken)
    assert stages.run("make", {}, [out], lambda: out.write_text("whole")) is True
    # A forced rerun cut short leaves no stamp either, though the first run's stamp and output were there.
    with pytest.raises(KeyboardInterrupt):
        Stages(tmp_path, force=True, log=lambda _: None).run("make", {}, [out], broken)
    assert stages.run("make", {}, [out], lambda: out.write_text("whole")) is True
    with pytest.raises(RuntimeError, match="without writing"):
        stages.run("other", {}, [tmp_path / "never"], lambda: None)


def test_key_hash_is_order_independent():
    assert key_hash({"a": 1, "b": [1, 2]}) == key_hash({"b": [1, 2], "a": 1}) != key_hash({"a": 2, "b": [1, 2]})


def test_a_work_dir_is_resumed_only_for_the_same_key(tmp_path):
    """A training stage resumes its checkpoint after an interruption, but never one written
    for other inputs (that would hand back the old model under the new key)."""
    work_dir, out = tmp_path / "train", tmp_path / "train" / "model.pt"
    stages = Stages(tmp_path, log=lambda _: None)

    def interrupted():
        (work_dir / "checkpoint.pt").write_text("epoch 1")
        raise KeyboardInterrupt

    seen = []

    def resuming():
        seen.append((work_dir / "checkpoint.pt").read_text() if (work_dir / "checkpoint.pt").exists() else None)
        out.write_text("model")

    with pytest.raises(KeyboardInterrupt):
        stages.run("train", {"lr": 1}, [out], interrupted, work_dir=work_dir)
    stages.run("train", {"lr": 1}, [out], resuming, work_dir=work_dir)
    assert seen == ["epoch 1"]                                          # same key: resumed
    (work_dir / "checkpoint.pt").write_text("epoch 6")
    stages.run("train", {"lr": 2}, [out], resuming, work_dir=work_dir)
    assert seen[-1] is None                                             # new key: started afresh
    (work_dir / "checkpoint.pt").write_text("epoch 6")
    Stages(tmp_path, force=True, log=lambda _: None).run("train", {"lr": 2}, [out], resuming, work_dir=work_dir)
    assert seen[-1] is None                                             # --retrain: afresh too
