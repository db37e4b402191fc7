"""Release-pipeline guarantees: atomic artefacts under kills, a lock per output, reproducible
bytes, verifiable reports, untrusted checkpoints, and a recipe loader that never crashes."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from conftest import write_recipe
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmsnet_export.checkpoint import load_checkpoint, save_checkpoint
from cmsnet_export.cli import main
from cmsnet_export.errors import CmsnetError, RecipeError
from cmsnet_export.models import build
from cmsnet_export.recipe import load_recipe

EXACT = "  - remove: {softmax: argmax}\n  - fuse_bn: {}\n  - export: {opset: 17}\n"


def _slow_recipe(tmp_path: Path, checkpoint: Path, data: Path, name: str = "slow") -> Path:
    """A recipe whose timing phase runs for minutes, in its own folder (same output name)."""
    (tmp_path / "slow-recipes").mkdir(exist_ok=True)
    recipe = write_recipe(tmp_path / "slow-recipes" / f"{name}.yaml", checkpoint, data, EXACT)
    # a fixed count: the stop rule would end a tiny network's timing within a second
    slow = "iterations: 100000, stop: null"
    recipe.write_text(recipe.read_text().replace("iterations: 3", slow))
    return recipe


class _Run:
    """A recipe run in a child process whose output is read by a thread, so no read can block
    the test: every wait has a deadline, and the output after the kill is what it had printed."""

    def __init__(self, recipe: Path, out: Path) -> None:
        env = {**os.environ, "CMSNET_QUIET": "1", "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cmsnet_export", str(recipe), "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        )  # fmt: skip
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen = ""
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)  # end of output

    def _collect(self, seconds: float, text: str | None = None) -> bool:
        """Collect output for up to ``seconds`` or until it ends; True once a line holds ``text``."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                break
            self.seen += line
            if text is not None and text in line:
                return True
        return False

    def wait_for(self, text: str, timeout: float = 120) -> str:
        if self._collect(timeout, text):
            return self.seen
        self.proc.kill()
        self.proc.wait(timeout=30)
        raise AssertionError(f"never saw {text!r} within {timeout} s; output:\n{self.seen}")

    def kill(self, sig: signal.Signals, timeout: float = 180) -> str:
        """Send ``sig``, wait for the process to end, and return everything it printed.

        The deadline guards against a hang, it times nothing: a run inside a long C call sees
        SIGTERM only when the call returns, and a CI host under load once took over 60 s. A run
        that outlives it is killed, and the failure shows what it printed."""
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=30)
            self._collect(10)
            raise AssertionError(
                f"still running {timeout} s after {sig.name}; output:\n{self.seen}"
            ) from None
        self._collect(10)
        return self.seen


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_kill_during_timing_keeps_previous_artefact(
    sig: signal.Signals, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    good = write_recipe(tmp_path / "slow.yaml", tiny_checkpoint, tiny_data, EXACT)
    main([str(good), "--out", str(out)])
    before = (out / "slow" / "report.json").read_bytes()
    recipe = _slow_recipe(tmp_path, tiny_checkpoint, tiny_data)
    run = _Run(recipe, out)
    # killed at the line that opens the timing phase, not after a sleep: the 100,000 timed
    # runs that follow it outlast a signal's delivery on any machine
    run.wait_for("timing reference and artefact")
    printed = run.kill(sig)
    assert run.proc.returncode != 0
    # the kill landed in the timing phase: it had begun, and nothing after it was reached
    after = printed.split("timing reference and artefact", 1)[1]
    assert "wrote" not in after and "report" not in after, printed
    assert (out / "slow" / "report.json").read_bytes() == before  # the previous one, intact
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".slow.tmp")]
    # cleaned on the way out after a SIGTERM; a SIGKILLed run leaves it for the next run
    assert len(leftovers) == (0 if sig == signal.SIGTERM else 1), leftovers
    # a SIGKILLed run's hidden folder never looks finished, and the next run removes it
    main([str(good), "--out", str(out)])
    assert not [p for p in out.iterdir() if p.name.startswith(".slow.tmp")]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_kill_during_calibration_publishes_nothing(
    sig: signal.Signals, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    # entropy calibration runs its threshold search in Python for many seconds, even at 65×97
    steps = EXACT + "  - quantize: {calibration: {frames: 8, method: entropy}}\n"
    recipe = write_recipe(tmp_path / "calib.yaml", tiny_checkpoint, tiny_data, steps)
    run = _Run(recipe, out)
    # killed at the line that opens calibration, not after a sleep it must outlast
    run.wait_for("entropy calibration on 8 frame(s)")
    assert run.proc.poll() is None, "the run ended before it could be killed during calibration"
    printed = run.kill(sig)
    assert run.proc.returncode != 0
    # the kill landed in calibration: it had begun, and the phase after it (SQNR) never did
    assert "calibration on 8 frame(s)" in printed and "SQNR" not in printed, printed
    assert not (out / "calib").exists()
    if sig == signal.SIGTERM:  # cleaned on the way out: not even the --out folder it created
        assert not out.exists()


def _publish_window_run(tmp_path: Path, checkpoint: Path, data: Path, out: Path) -> Path:
    """A first artefact in ``out``, and a second recipe of the same name that differs only in its
    description, so the folder in place tells which of the two it is."""
    first = write_recipe(tmp_path / "pub.yaml", checkpoint, data, EXACT)
    main([str(first), "--out", str(out)])
    (tmp_path / "second").mkdir()
    second = write_recipe(tmp_path / "second" / "pub.yaml", checkpoint, data, EXACT)
    second.write_text(second.read_text() + "description: the second run\n")
    return second


def _complete(folder: Path) -> dict:
    """The folder's report, after checking every file it lists is there with its sha256."""
    from cmsnet_export.bench import sha256

    report = json.loads((folder / "report.json").read_text())
    for name, entry in report["files"].items():
        assert sha256(folder / name) == entry["sha256"], name
    return report


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_kill_inside_the_publishing_window_leaves_a_whole_artefact(
    sig: signal.Signals, tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    from cmsnet_export.pipeline.publish import PAUSE_IN_PUBLISH

    out = tmp_path / "out"
    second = _publish_window_run(tmp_path, tiny_checkpoint, tiny_data, out)
    marker = tmp_path / "in-window"
    env = {**os.environ, "CMSNET_QUIET": "1", PAUSE_IN_PUBLISH: str(marker)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cmsnet_export", str(second), "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        # a shell's background job ignores SIGINT, and Python then never raises KeyboardInterrupt
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.time() + 120
    while not marker.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert marker.exists(), "the run never reached the publishing window"
    hidden = [p.name for p in out.iterdir() if p.name.startswith(".pub.")]
    assert any(".tmp-" in h for h in hidden), hidden  # the old artefact, swapped out
    proc.send_signal(sig)
    proc.wait(timeout=60)
    assert proc.returncode != 0
    # at no point is there no artefact: the one in place is whole, and it is the new one
    assert _complete(out / "pub")["recipe"]["description"] == "the second run"
    left = [p for p in out.iterdir() if p.name.startswith((".pub.tmp", ".pub.old"))]
    if sig == signal.SIGKILL:
        assert left, "a SIGKILLed run cannot clean up: its temporary folder should be there"
        main([str(second), "--out", str(out)])  # the next run removes it
        assert not [p for p in out.iterdir() if p.name.startswith((".pub.tmp", ".pub.old"))]
    else:
        assert left == []


def test_publishing_without_an_atomic_exchange_restores_the_old_artefact(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On a filesystem without RENAME_EXCHANGE the old artefact is moved aside: an interrupt
    between the two renames puts it back, and so does the next run after a SIGKILL."""
    from cmsnet_export import pipeline
    from cmsnet_export.pipeline import publish

    out = tmp_path / "out"
    second = _publish_window_run(tmp_path, tiny_checkpoint, tiny_data, out)
    monkeypatch.setattr(publish, "_exchange", lambda a, b: False)

    def interrupted() -> None:
        assert not (out / "pub").exists()  # inside the window: moved aside
        raise KeyboardInterrupt

    monkeypatch.setattr(publish, "_pause_for_tests", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_recipe(second, out_dir=out, log=lambda _: None)
    assert _complete(out / "pub")["recipe"]["description"] == ""
    # a SIGKILL in the same place leaves the old artefact aside under a dead pid
    os.replace(out / "pub", out / ".pub.old-999999999")
    missing = tmp_path / "second" / "pub.yaml"
    missing.write_text(missing.read_text().replace(str(tiny_checkpoint), str(tmp_path / "none")))
    with pytest.raises(CmsnetError):
        pipeline.run_recipe(missing, out_dir=out, log=lambda _: None)
    assert _complete(out / "pub")["recipe"]["description"] == ""  # restored by the next run
    assert not list(out.glob(".pub.old-*"))


def test_second_writer_fails_clearly_while_first_runs(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    recipe = _slow_recipe(tmp_path, tiny_checkpoint, tiny_data, name="locked")
    run = _Run(recipe, out)
    try:
        run.wait_for("step 1/3")
        with pytest.raises(SystemExit) as exc:
            main([str(recipe), "--out", str(out)])
        assert exc.value.code == 2
        assert f"another run (pid {run.proc.pid}) is writing" in capsys.readouterr().err
    finally:
        run.kill(signal.SIGTERM)
    assert not (out / "locked").exists()


def _written_hashes(folder: Path) -> dict[str, str]:
    """The sha256 of each file a run left in ``folder``, hashed here from the bytes on disk, but
    the report.* files (they carry the date, the timings and the run's duration)."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.iterdir())
        if p.is_file() and not p.name.startswith("report.")
    }


def test_same_recipe_twice_gives_same_bytes_and_numbers(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path
) -> None:
    recipe = write_recipe(tmp_path / "repro.yaml", tiny_checkpoint, tiny_data, EXACT)
    reports = []
    for run in ("a", "b"):
        main([str(recipe), "--out", str(tmp_path / run)])
        reports.append(json.loads((tmp_path / run / "repro" / "report.json").read_text()))
    a, b = reports
    written = [_written_hashes(tmp_path / run / "repro") for run in ("a", "b")]
    assert "model.onnx" in written[0] and written[0] == written[1]
    for report, files in zip(reports, written, strict=True):
        assert report["artifact_sha256"] == files[report["artifact"]]  # the bytes it names
    assert a["accuracy"]["artifact"] == b["accuracy"]["artifact"]
    assert a["data"]["eval_frames"] == b["data"]["eval_frames"]
    assert a["environment"]["packages"]["torch"] and a["recipe"]["seed"] == 0


def test_verify_detects_a_swapped_artefact(
    tiny_checkpoint: Path, tiny_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = write_recipe(tmp_path / "v.yaml", tiny_checkpoint, tiny_data, EXACT)
    main([str(recipe), "--out", str(tmp_path / "out")])
    folder = tmp_path / "out" / "v"
    main(["verify", str(folder)])
    assert "verified" in capsys.readouterr().err
    with open(folder / "model.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(SystemExit) as exc:
        main(["verify", str(folder)])
    assert exc.value.code == 2
    assert "model.onnx does not match its sha256" in capsys.readouterr().err


def test_legacy_checkpoints_need_an_explicit_flag(tmp_path: Path) -> None:
    model = build("CM3", input_size=(65, 97))
    safe = save_checkpoint(model, tmp_path / "m.safetensors")
    legacy = tmp_path / "m.pt"
    torch.save(model.state_dict(), legacy)
    legacy.with_suffix(".json").write_text(safe.with_suffix(".json").read_text())
    with pytest.raises(CmsnetError, match="pickles and can run code"):
        load_checkpoint(legacy)
    assert load_checkpoint(legacy, allow_pickle=True).config.name == "CM3"
    evil = tmp_path / "evil.pt"
    torch.save({"x": object()}, evil)  # not loadable with weights_only=True
    with pytest.raises(CmsnetError, match="cannot read legacy checkpoint"):
        load_checkpoint(evil, allow_pickle=True, expected=model.config)


def test_nan_weights_are_refused(tmp_path: Path) -> None:
    model = build("CM3", input_size=(65, 97))
    with torch.no_grad():
        model.classifier.weight[0, 0] = float("inf")
    path = save_checkpoint(model, tmp_path / "m.safetensors")
    with pytest.raises(CmsnetError, match=r"NaN or Inf in tensors classifier\.weight"):
        load_checkpoint(path)


def test_class_count_mismatch_names_tensors(tmp_path: Path) -> None:
    path = save_checkpoint(
        build("CM3", num_classes=4, input_size=(65, 97)), tmp_path / "m.safetensors"
    )
    with pytest.raises(CmsnetError, match="num_classes: file has 4, expected 10"):
        load_checkpoint(path, expected=build("CM3").config)


def test_output_name_cannot_escape_the_output_folder(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text("name: ../../etc\nmodel: {checkpoint: x.safetensors}\nsteps: [export: {}]\n")
    with pytest.raises(RecipeError, match="name: String should match pattern"):
        load_recipe(path)


yaml_scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.text(max_size=6))
yaml_values = st.recursive(
    yaml_scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=3), st.dictionaries(st.text(max_size=8), children, max_size=3)
    ),
    max_leaves=10,
)
step_names = st.sampled_from(
    ["remove", "fuse_bn", "export", "quantize", "fp16", "output_stride", "x"]
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    top=st.dictionaries(
        st.sampled_from(["name", "model", "data", "report", "seed", "zz"]), yaml_values, max_size=4
    ),
    steps=st.lists(st.dictionaries(step_names, yaml_values, min_size=1, max_size=2), max_size=4),
    raw=st.binary(max_size=40),
)
def test_recipe_loader_either_loads_or_raises_our_error(
    tmp_path: Path, top: dict, steps: list, raw: bytes
) -> None:
    import yaml

    for text in (yaml.safe_dump({**top, "steps": steps}), raw.decode("latin-1")):
        path = tmp_path / "r.yaml"
        path.write_text(text, encoding="utf-8")
        with contextlib.suppress(RecipeError):
            load_recipe(path)
