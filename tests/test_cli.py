"""The command line as a user runs it: `simplace segment` and `simplace models`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from app.models import registry
from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_torchscript, write_scenes


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True)


def test_segment_writes_masks_and_overlays(tmp_path: Path) -> None:
    net = synthetic_torchscript(tmp_path / "net")
    imgs = write_scenes(tmp_path / "in", 3, "q", 0, 60, 80)
    (imgs / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    out = tmp_path / "out"
    r = run("segment", str(imgs), "--segmenter", str(net), "-o", str(out), "--overlay")
    assert r.returncode == 3, r.stderr  # done, but an input was refused
    assert "skipped" in r.stderr and "broken.png" in r.stderr and "1 of 4 inputs were refused" in r.stderr
    for i in range(3):
        mask = np.asarray(Image.open(out / f"q_{i:04d}.png"))
        assert mask.shape == (60, 80) and set(np.unique(mask)) <= {0, 255} and (mask == 255).mean() > 0.05
        assert Image.open(out / f"q_{i:04d}_overlay.png").size == (80, 60)
    # with the priors from an index
    refs = write_scenes(tmp_path / "refs", 4, "placeA", 10)
    write_scenes(refs, 4, "placeB", 50)
    index = build_index(refs, tmp_path / "idx", str(net), progress=False)
    r = run(
        "segment", str(imgs / "q_0000.png"), "--index", str(index), "-o", str(tmp_path / "out2"), "--k", "2", "--l", "4"
    )
    assert r.returncode == 0, r.stderr
    assert np.asarray(Image.open(tmp_path / "out2" / "q_0000.png")).shape == (60, 80)
    # the priors' passes in torch give the same mask, byte for byte
    r = run("segment", str(imgs / "q_0000.png"), "--index", str(index), "-o", str(tmp_path / "out3"), "--k", "2",
            "--l", "4", "--priors", "torch")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out3" / "q_0000.png").read_bytes() == (tmp_path / "out2" / "q_0000.png").read_bytes()
    r = run("segment", str(imgs / "q_0000.png"), "--index", str(index), "-o", str(tmp_path), "--priors", "gpu")
    assert r.returncode == 2
    assert "argument --priors: invalid choice: 'gpu' (choose from 'auto', 'numpy', 'torch')" in r.stderr


def test_build_takes_the_classes_the_fusion_updates(tmp_path: Path) -> None:
    net = synthetic_torchscript(tmp_path / "net")
    refs = write_scenes(tmp_path / "refs", 3, "placeA", 10)
    write_scenes(refs, 3, "placeB", 50)
    out = tmp_path / "idx"
    build = ("index", "build", "--images", str(refs), "--segmenter", str(net))
    r = run(*build, "--out", str(out), "--fusion-classes", "sky")
    assert r.returncode == 0, r.stderr
    # 6 references: no test can reach alpha, and the build says so and what to do
    assert "warning: 6 references were calibrated; the default's tests need at least 20 to reach alpha = 0.05" in (
        " ".join(r.stderr.split())
    )
    info = run("index", "info", str(out), "--json")
    assert info.returncode == 0 and '"fusion_classes": [\n    "road",\n    "sky"\n  ]' in info.stdout
    r = run(*build, "--out", str(tmp_path / "bad"), "--fusion-classes", "road,sea")
    assert r.returncode == 2 and "'sea' is not a class of the segmenter; it has road, building, sky, void" in r.stderr


def test_user_errors_are_one_line_not_a_traceback(tmp_path: Path) -> None:
    r = run("segment", str(tmp_path / "missing.png"), "--segmenter", "espnet-camvid", "-o", str(tmp_path))
    assert r.returncode == 2 and r.stderr.startswith("simplace: error:") and "Traceback" not in r.stderr
    r = run("index", "info", str(tmp_path))
    assert r.returncode == 2 and "is not an index" in r.stderr


def test_models_lists_every_builtin() -> None:
    r = run("models")
    assert r.returncode == 0
    for name in ("espnet-camvid", "espnet-cityscapes", "espnetv2-s0.5-cityscapes", "espnetv2-s2.0-cityscapes"):
        assert name in r.stdout
    assert "road = road" in r.stdout and "thumbnail, encoder-grid" in r.stdout
    assert r.stdout.count("label maps (--label-map): camvid, cityscapes, cityscapes-trainids") == len(registry.names())


def test_a_reader_that_leaves_early_gets_no_traceback() -> None:
    # `simplace models | head -0`: the pipe is closed before the command writes (it takes a second to start)
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "models"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None
    p.stdout.close()
    err = p.communicate(timeout=60)[1].decode()
    assert p.returncode == 141 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_evaluate_help_names_every_condition() -> None:
    from app.evaluation.conditions import CONDITIONS

    r = run("evaluate", "--help")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())  # argparse wraps the help
    assert all(c in text for c in CONDITIONS), [c for c in CONDITIONS if c not in text]


def test_every_option_of_every_command_says_what_it_does() -> None:
    import argparse

    from app.cli import build_parser

    missing: list[str] = []

    def walk(parser: argparse.ArgumentParser, path: list[str]) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif not action.help:
                missing.append(" ".join([*path, *(action.option_strings or [action.dest])]))

    walk(build_parser(), ["simplace"])
    assert not missing, missing
    text = build_parser()._subparsers._group_actions[0].choices["evaluate"].format_help()  # type: ignore[union-attr]
    assert "(default: 3)" in text and "camvid" in text  # defaults and the label maps are shown
