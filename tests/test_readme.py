"""The README's two set-up commands are the ones CI and users run."""

from __future__ import annotations

import re

from .conftest import REPO


def _commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    setup = text.split("## Set-up on a fresh machine", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```\n(.+?)\n```", setup)


def test_readme_has_exactly_two_setup_commands():
    cmds = _commands()
    assert len(cmds) == 2
    assert "ppf-meam demo" in cmds[0]
    assert "pytest" in cmds[1] and "cargo test" in cmds[1]


def test_ci_runs_the_readme_test_command():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert _commands()[1] in ci


def test_the_readmes_camera_file_example_is_a_camera_file(tmp_path):
    import numpy as np

    from ppf_meam.capture import read_camera_file
    from ppf_meam.estimator import Scene

    text = (REPO / "README.md").read_text()
    examples = re.findall(r"```json\n(.+?)\n```", text, flags=re.S)
    assert examples, "the README shows a camera.json"
    for i, example in enumerate(examples):
        path = tmp_path / f"camera{i}.json"
        path.write_text(example)
        cam = read_camera_file(path)
        # ... and a Scene takes it (the calibration's checks are the Scene's).
        scene = Scene(np.zeros((1024, 1280), np.uint8), np.ones((4, 4, 3), np.float32), cam.K, cam.dist, cam.T_cam_sensor, units=cam.units, roi=cam.roi)
        assert scene.T_cam_sensor.shape == (4, 4)
