"""Rendering (render_mode="rgb_array", RecordVideo) and episode recordings (RecordEpisode, and
`junction replay` of a Python-recorded episode), against a real server."""

from __future__ import annotations

import json
import subprocess
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from junction_gym import (
    JunctionEnv,
    JunctionError,
    JunctionVectorEnv,
    RecordEpisode,
    ReplayMismatch,
    Server,
)
from junction_gym.recording import fnv1a64, replay, state_hash

EGO = (235, 70, 215)  # server/src/render/palette.rs


def _go_when_offered(mask: np.ndarray) -> int:
    offered = np.flatnonzero(mask[1:])
    return int(offered[-1]) + 1 if offered.size else 0


def test_rgb_array_frames_come_from_the_bytes(server: Server) -> None:
    env = JunctionEnv(server=server, render_mode="rgb_array", density=0.0)
    try:
        assert env.metadata["render_modes"] == ["rgb_array"]
        assert env.metadata["render_fps"] == 5, "one frame per 0.2 s step"
        env.reset(seed=3)
        frame = env.render()
        assert frame is not None
        assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
        assert not frame.flags.writeable, "a view on the reply, not a per-element copy"
        # The waiting ego (magenta) is drawn below the junction centre, on the stem.
        ego = np.all(frame == EGO, axis=2)
        rows, cols = np.nonzero(ego)
        assert rows.size > 20
        assert rows.min() > 200 and 295 < cols.mean() < 315
    finally:
        env.close()


def test_render_size_and_a_fresh_frame_per_step(server: Server) -> None:
    env = JunctionEnv(server=server, render_mode="rgb_array", render_size=(160, 90), density=0.3)
    try:
        env.reset(seed=5)
        first = env.render()
        assert first is not None and first.shape == (90, 160, 3)
        env.step(0)
        second = env.render()
        assert second is not None
        assert not np.array_equal(first, second), "traffic moved"
    finally:
        env.close()
    with pytest.raises(ValueError, match="render_size"):
        JunctionEnv(server=server, render_mode="rgb_array", render_size=(0, 10))


def test_check_env_passes_with_rendering(server: Server) -> None:
    env = gym.make("junction/TJunctionLeft-v0", server=server, render_mode="rgb_array")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=False)
        assert [str(w.message) for w in caught] == []
    finally:
        env.close()


def test_vector_env_renders_every_env(server: Server) -> None:
    envs = JunctionVectorEnv(3, server=server, render_mode="rgb_array", render_size=(80, 60))
    try:
        assert envs.metadata["render_fps"] == 5
        envs.reset(seed=1)
        frames = envs.render()
        assert frames is not None and len(frames) == 3
        assert all(f.shape == (60, 80, 3) and f.dtype == np.uint8 for f in frames)
    finally:
        envs.close()


def test_render_errors_are_junction_errors(server: Server) -> None:
    envs = JunctionVectorEnv(2, server=server)
    try:
        with pytest.raises(JunctionError) as err:
            envs.client.render(envs.handle, 2)
        assert err.value.code == "malformed" and "out of range" in err.value.message
        with pytest.raises(JunctionError) as err:
            envs.client.render(envs.handle + 1000)
        assert err.value.code == "unknown_handle"
        with pytest.raises(JunctionError) as err:
            envs.client.render(envs.handle, width=5000)
        assert err.value.code == "malformed"
    finally:
        envs.close()


def test_record_video_writes_an_episode(server: Server, tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    env = JunctionEnv(
        server=server,
        render_mode="rgb_array",
        render_size=(320, 208),
        # One simulation step per env step, so the go is filmed too (smooth video).
        overrides={"env.fast_forward": False},
    )
    wrapped = gym.wrappers.RecordVideo(env, str(tmp_path / "videos"), disable_logger=True)
    try:
        _, info = wrapped.reset(seed=2)
        steps, done = 0, False
        while not done:
            _, _, terminated, truncated, info = wrapped.step(_go_when_offered(info["action_mask"]))
            done = terminated or truncated
            steps += 1
        assert steps > 5, "the go took several simulation steps"
    finally:
        wrapped.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_vector_record_video_writes_a_video(server: Server, tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    from gymnasium.wrappers.vector import RecordVideo

    envs = JunctionVectorEnv(2, server=server, render_mode="rgb_array", render_size=(160, 96))
    wrapped = RecordVideo(envs, str(tmp_path / "videos"), video_length=12, disable_logger=True)
    try:
        wrapped.reset(seed=3)
        for _ in range(12):
            wrapped.step(np.zeros(2, dtype=np.int64))
    finally:
        wrapped.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_fnv1a_matches_the_reference_vectors() -> None:
    assert fnv1a64(b"") == 0xCBF29CE484222325
    assert fnv1a64(b"a") == 0xAF63DC4C8601EC8C
    assert fnv1a64(b"foobar") == 0x85944171F73967E8
    raw = np.float32(1.0).tobytes() + bytes([1, 0]) + np.float32(0.5).tobytes() + bytes([1])
    assert state_hash([1.0], [1, 0], [0.5], [True]) == f"{fnv1a64(raw):016x}"


def _play(env: gym.Env, seed: int, options: dict | None = None) -> int:
    _, info = env.reset(seed=seed, options=options)
    steps, done = 0, False
    rng = np.random.default_rng(seed)
    while not done:
        mask = info["action_mask"]
        # Mostly wait, sometimes try a go (offered or not: a refused one is replaced).
        action = int(rng.integers(1, 4)) if rng.random() < 0.15 else 0
        if rng.random() < 0.1:
            action = _go_when_offered(mask)
        _, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        steps += 1
    return steps


def test_a_python_recording_replays_in_rust(
    server: Server, junction_bin: Path, tmp_path: Path
) -> None:
    env = RecordEpisode(
        JunctionEnv(server=server, density=0.2, overrides={"shield.extra_margin": 0.5}),
        folder=tmp_path / "episodes",
    )
    try:
        steps = _play(env, seed=41)
        first = env.save(tmp_path / "first.json")
        # A second episode, with options for this reset only, and the seed sequence continued.
        _play(env, seed=42, options={"overrides": {"density": 0.35}})
        second = env.save(tmp_path / "second.json")
        env.reset()
        assert env.recording is not None and env.recording["seed"] != 42
    finally:
        env.close()
    rec = json.loads(first.read_text())
    assert rec["format"] == "junction-recording" and rec["version"] == 1
    assert rec["scenario"] == "t-junction-left" and rec["toml"] is None
    assert rec["overrides"] == {"shield.extra_margin": 0.5, "density": 0.2}
    assert len(rec["steps"]) == steps and rec["outcomes"][0] is not None
    assert json.loads(second.read_text())["options"] == {"density": 0.35}
    assert sorted(p.name for p in (tmp_path / "episodes").iterdir()) == [
        "episode-41.json",
        "episode-42.json",
    ]
    for path in (first, second):
        result = subprocess.run(
            [str(junction_bin), "replay", str(path), "--gif", str(tmp_path / "replay.gif")],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert result.returncode == 0, result.stdout + result.stderr
        assert "every hash equal" in result.stdout
    assert (tmp_path / "replay.gif").read_bytes()[:6] == b"GIF89a"
    # A changed action is caught: non-zero exit, naming the step.
    changed = json.loads(first.read_text())
    k = next(i for i, s in enumerate(changed["steps"]) if s["actions"] == [0])
    changed["steps"][k]["hash"] = "0" * 16
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(changed))
    result = subprocess.run(
        [str(junction_bin), "replay", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"step {k + 1} differs" in result.stderr


def test_a_rust_recording_replays_into_a_python_env(
    server: Server, junction_bin: Path, tmp_path: Path
) -> None:
    path = tmp_path / "rust.json"
    result = subprocess.run(
        [
            str(junction_bin),
            "render",
            "--scenario",
            "t-junction-left",
            "--seed",
            "8",
            "--policy",
            "go-when-safe",
            "--out",
            str(tmp_path / "frame.png"),
            "--record",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    rec = json.loads(path.read_text())
    env = JunctionEnv(server=server, toml=rec["toml"])
    try:
        assert replay(rec, env) == len(rec["steps"])
        rec["steps"][-1]["hash"] = "0" * 16
        with pytest.raises(ReplayMismatch, match=f"step {len(rec['steps'])} differs"):
            replay(rec, env)
    finally:
        env.close()


def test_parallel_env_renders(server: Server) -> None:
    pytest.importorskip("pettingzoo")
    from junction_gym import JunctionParallelEnv

    env = JunctionParallelEnv(server=server, render_mode="rgb_array", render_size=(120, 80))
    try:
        assert env.metadata["render_fps"] == 5
        env.reset(seed=2)
        frame = env.render()
        assert frame is not None and frame.shape == (80, 120, 3)
    finally:
        env.close()
