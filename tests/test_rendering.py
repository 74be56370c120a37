"""Rendering: the headless OpenGL backend, one clear error instead of an abort, the MuJoCo viewer
of ``render_mode="human"`` and its overlays.

MuJoCo reads ``MUJOCO_GL`` once, at its import, so whatever depends on the environment runs
in a fresh interpreter with ``MUJOCO_GL``, ``DISPLAY`` and ``WAYLAND_DISPLAY`` as each test
sets them.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pytest

from fbmpc_gym import _gl
from fbmpc_gym.envs import PolishingEnv, rendering

ROOT = Path(__file__).resolve().parents[1]
_DISPLAY_VARS = ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")


def _run(code: str, tmp_path: Path, timeout: float = 240, **env_vars: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter with no display and MUJOCO_GL unset, plus
    ``env_vars``; in ``tmp_path`` (MuJoCo writes MUJOCO_LOG.TXT to the working directory)."""
    env = {k: v for k, v in os.environ.items() if k not in _DISPLAY_VARS}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    env.update(env_vars)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout)


def _last_json(done: subprocess.CompletedProcess) -> dict:
    assert done.returncode == 0, f"rc {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return json.loads(done.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- backend choice
def _probes(**results):
    return {name: (lambda why=why: why) for name, why in results.items()}


def test_choose_backend_prefers_egl_then_osmesa_without_display() -> None:
    both = _probes(egl=None, osmesa=None)
    assert _gl.choose_backend({}, "linux", probes=both) == _gl.BackendChoice("egl", "auto")
    no_egl = _probes(egl="no EGL device", osmesa=None)
    assert _gl.choose_backend({}, "linux", probes=no_egl) == _gl.BackendChoice(
        "osmesa", "auto", (("egl", "no EGL device"),))
    none = _gl.choose_backend({}, "linux", probes=_probes(egl="no EGL device", osmesa="not found"))
    assert none.backend is None and none.source == "none"
    assert none.describe_failures() == "egl: no EGL device; osmesa: not found"


@pytest.mark.parametrize(
    "environ, platform, imported, expected",
    [
        ({"MUJOCO_GL": "OSMesa "}, "linux", False, ("osmesa", "user")),  # never overridden
        ({"DISPLAY": ":0"}, "linux", False, ("", "display")),
        ({"WAYLAND_DISPLAY": "wayland-0"}, "linux", False, ("", "display")),
        ({}, "darwin", False, ("", "platform")),
        ({}, "linux", True, ("", "late")),
        ({"MUJOCO_GL": ""}, "darwin", False, ("", "platform")),  # empty counts as unset
    ],
)
def test_choose_backend_leaves_other_cases_to_mujoco(environ, platform, imported, expected) -> None:
    def fail():
        raise AssertionError("no probe should run")

    choice = _gl.choose_backend(environ, platform, imported, probes={"egl": fail, "osmesa": fail})
    assert (choice.backend, choice.source) == expected


def test_choose_backend_respects_a_preset_pyopengl_platform() -> None:
    choice = _gl.choose_backend({"PYOPENGL_PLATFORM": "osmesa"}, "linux",
                                probes=_probes(egl=None, osmesa=None))
    assert choice.backend == "osmesa"
    assert choice.failures == (("egl", "PYOPENGL_PLATFORM is 'osmesa'"),)


# --------------------------------------------------------------------------- headless rendering
_HEADLESS_SCRIPT = """
    import json, os, sys, warnings
    import numpy as np
    import gymnasium as gym
    import fbmpc_gym
    from fbmpc_gym import _gl
    out = {"mujoco_gl": os.environ.get("MUJOCO_GL"), "source": _gl.CHOICE.source}
    env = gym.make(fbmpc_gym.ENV_ID, render_mode="rgb_array", width=96, height=64)
    env.reset(seed=0)
    a, b = env.render(), env.render()
    out["shape"], out["dtype"], out["std"] = list(a.shape), str(a.dtype), float(a.std())
    out["same_twice"] = bool(np.array_equal(a, b))
    env.close()
    # larger than the scene's 640 x 480 offscreen buffer
    big = gym.make(fbmpc_gym.ENV_ID, render_mode="rgb_array", width=800, height=600)
    big.reset(seed=0)
    out["big_shape"] = list(big.render().shape)
    big.close()
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(gym.make(fbmpc_gym.ENV_ID).unwrapped)  # renders every declared mode
        sb3_check_env(gym.make(fbmpc_gym.ENV_ID).unwrapped)
    out["human_warning"] = any("needs a display" in str(w.message) for w in caught)
    print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def headless(tmp_path_factory) -> dict:
    """The headless script's results (MUJOCO_GL unset, no display)."""
    return _last_json(_run(_HEADLESS_SCRIPT, tmp_path_factory.mktemp("headless")))


def test_headless_import_selects_a_backend_and_renders(headless) -> None:
    assert headless["source"] == "auto" and headless["mujoco_gl"] in _gl.HEADLESS_BACKENDS
    assert headless["shape"] == [64, 96, 3] and headless["dtype"] == "uint8"
    assert headless["std"] > 0 and headless["same_twice"]


def test_render_larger_than_the_scene_offscreen_buffer(headless) -> None:
    assert headless["big_shape"] == [600, 800, 3]


def test_checkers_pass_headless_with_mujoco_gl_unset(headless) -> None:
    """Gymnasium's check_env with its render check (it makes the env in every declared
    mode, "human" included) and SB3's check_env."""
    assert headless["human_warning"]


def test_backend_choice_reaches_worker_processes(tmp_path) -> None:
    done = _run("""
        import json, subprocess, sys
        import fbmpc_gym
        child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('MUJOCO_GL'))"],
                               capture_output=True, text=True)
        print(json.dumps({"child": child.stdout.strip()}))
    """, tmp_path)
    assert _last_json(done)["child"] in _gl.HEADLESS_BACKENDS


def test_falls_back_to_osmesa_when_egl_has_no_device(tmp_path) -> None:
    """glvnd's libEGL reads its vendor list from __EGL_VENDOR_LIBRARY_FILENAMES: an empty
    list leaves EGL without a device."""
    done = _run("""
        import json
        import fbmpc_gym
        from fbmpc_gym import _gl
        from fbmpc_gym.envs import PolishingEnv
        from fbmpc_gym.envs.rendering import RenderingUnavailableError
        out = {"backend": _gl.CHOICE.backend, "failures": _gl.CHOICE.failures}
        env = PolishingEnv(render_mode="rgb_array", width=64, height=48)
        env.reset(seed=0)
        errors = []
        for _ in range(2):
            try:
                out["shape"] = list(env.render().shape)
            except RenderingUnavailableError as exc:
                errors.append(str(exc))
        out["errors"] = errors
        print(json.dumps(out))
    """, tmp_path, __EGL_VENDOR_LIBRARY_FILENAMES=os.devnull)
    out = _last_json(done)
    if out["backend"] == "egl":
        pytest.skip("this libEGL ignores __EGL_VENDOR_LIBRARY_FILENAMES: cannot hide EGL here")
    assert out["failures"][0][0] == "egl"
    if _gl.probe_osmesa() is None:
        assert out["backend"] == "osmesa" and out["shape"] == [48, 64, 3] and not out["errors"]
        # renderers are closed before the OSMesa module is torn down at exit
        assert "Exception ignored" not in done.stderr, done.stderr
    else:
        assert out["backend"] is None and len(out["errors"]) == 2
        assert all("MUJOCO_GL" in e and "no EGL device" in e for e in out["errors"])


_TWICE = """
    import json
    {imports}
    from fbmpc_gym.envs import PolishingEnv
    from fbmpc_gym.envs.rendering import RenderingUnavailableError
    errors = []
    for _ in range(2):
        env = PolishingEnv(render_mode="rgb_array", width=64, height=48)
        env.reset(seed=0)
        try:
            env.render()
        except RenderingUnavailableError as exc:
            errors.append(str(exc))
    print(json.dumps({{"errors": errors}}))
"""


def test_mujoco_imported_first_gives_one_clear_error_not_an_abort(tmp_path) -> None:
    """mujoco imported before fbmpc_gym keeps GLFW: without a display the second render
    used to abort the interpreter (rc 134)."""
    done = _run(_TWICE.format(imports="import mujoco; import fbmpc_gym"), tmp_path)
    errors = _last_json(done)["errors"]
    assert len(errors) == 2 and errors[0] == errors[1]
    assert "MUJOCO_GL=egl" in errors[0] and "imported before fbmpc_gym" in errors[0]


def test_a_failing_user_backend_is_reported_and_not_retried(tmp_path) -> None:
    done = _run(_TWICE.format(imports="import fbmpc_gym"), tmp_path, MUJOCO_GL="egl",
                __EGL_VENDOR_LIBRARY_FILENAMES=os.devnull)
    errors = _last_json(done)["errors"]
    if not errors:
        pytest.skip("this libEGL ignores __EGL_VENDOR_LIBRARY_FILENAMES: EGL cannot be made to fail")
    assert len(errors) == 2 and errors[0] == errors[1]
    assert "MUJOCO_GL='egl'" in errors[0] and "stays disabled" in errors[0]


def test_no_backend_error_names_mujoco_gl_and_never_touches_opengl(monkeypatch) -> None:
    monkeypatch.setattr(_gl, "CHOICE", _gl.BackendChoice(
        None, "none", (("egl", "no EGL device"), ("osmesa", "libOSMesa not found"))))
    monkeypatch.setattr(rendering, "_failure", None)
    monkeypatch.setattr(mujoco, "Renderer", lambda *a, **k: pytest.fail("an OpenGL context was tried"))
    env = PolishingEnv(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(2):
        with pytest.raises(rendering.RenderingUnavailableError, match="MUJOCO_GL") as info:
            env.render()
        assert "egl: no EGL device; osmesa: libOSMesa not found" in str(info.value)


def test_a_failed_context_is_not_retried_by_another_env(monkeypatch) -> None:
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(rendering, "_failure", None)
    monkeypatch.setattr(rendering, "_known_failure", lambda: None)
    monkeypatch.setattr(mujoco, "Renderer", broken)
    for _ in range(2):
        env = PolishingEnv(render_mode="rgb_array")
        env.reset(seed=0)
        with pytest.raises(rendering.RenderingUnavailableError, match="gladLoadGL error"):
            env.render()
    assert len(calls) == 1


# --------------------------------------------------------------------------- render_mode="human"
def test_human_mode_without_display_warns_and_runs(tmp_path) -> None:
    done = _run("""
        import json, warnings
        import numpy as np
        import gymnasium as gym
        import fbmpc_gym
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env = gym.make(fbmpc_gym.ENV_ID, render_mode="human")
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(np.zeros(6))
        print(json.dumps({"render": env.render(), "type": type(env).__name__,
                          "warnings": [str(w.message) for w in caught]}))
        env.close()
    """, tmp_path)
    out = _last_json(done)
    assert out["render"] is None and out["type"] != "HumanRendering"
    (message,) = [w for w in out["warnings"] if "needs a display" in w]
    assert "DISPLAY" in message and "rgb_array" in message and "xvfb-run" in message


@pytest.fixture(scope="module")
def display():
    """A display for the viewer: $DISPLAY if set, else a private Xvfb; skipped without both."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("no DISPLAY and no Xvfb (Debian: apt-get install xvfb) to open the MuJoCo viewer")
    read, write = os.pipe()
    server = subprocess.Popen([xvfb, "-displayfd", str(write), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                              pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    with os.fdopen(read) as pipe:
        number = pipe.readline().strip()
    if not number:
        server.kill()
        pytest.skip("Xvfb did not start")
    try:
        yield f":{number}"
    finally:
        server.terminate()
        server.wait(10)


def test_human_viewer_follows_simulation_time_with_force_overlays(display, tmp_path) -> None:
    done = _run("""
        import json, time
        import numpy as np
        import gymnasium as gym
        import fbmpc_gym
        from fbmpc_gym.agents.baselines import JointPDPolicy
        env = gym.make(fbmpc_gym.ENV_ID, render_mode="human", tilt_deg=2.0)
        obs, info = env.reset(seed=0)
        policy = JointPDPolicy(env)
        start = time.perf_counter()
        steps = 600  # 1.2 s: into the contact phase, where the reference ramps up
        for _ in range(steps):
            obs, _, _, _, info = env.step(policy.predict(obs)[0])
        wall = time.perf_counter() - start
        env.render()  # draws the current state
        viewer = env.unwrapped._viewer
        fig = viewer.figure
        n = int(fig.linepnt[1])
        out = {"wall": wall, "sim": steps * env.unwrapped.dt, "running": viewer.is_running,
               "text": viewer.text, "points": n, "ref_last": float(fig.linedata[1, 2 * n - 1]),
               "t_last": float(fig.linedata[1, 2 * n - 2]), "time": info["time"],
               "force_ref": float(obs["force_ref"][0]), "force": info["contact_force_normal"],
               "arrows": viewer.handle.user_scn.ngeom}
        env.close()
        out["running_after_close"] = viewer.is_running
        print(json.dumps(out))
    """, tmp_path, timeout=180, DISPLAY=display)
    out = _last_json(done)
    assert out["running"] and not out["running_after_close"]
    assert out["wall"] >= 0.9 * out["sim"], "not paced to the simulation time"
    assert out["t_last"] == pytest.approx(out["time"])
    assert out["ref_last"] == pytest.approx(out["force_ref"]) and 10.0 < out["force_ref"] < 20.0
    assert out["points"] >= 30  # one per 1/60 s of simulation time, at least
    assert f"reference {out['force_ref']:.1f} N" in out["text"]
    assert f"force {out['force']:.1f} N" in out["text"] and "tilt +2.0 deg" in out["text"]
    assert out["arrows"] >= 1  # the reference arrow (the red one only while in contact)


def test_human_viewer_rejects_bad_settings() -> None:
    """Checked before any window opens."""
    env = PolishingEnv()
    with pytest.raises(ValueError, match="frame_period_s must be a finite number > 0"):
        rendering.HumanViewer(env.model, env.data, frame_period_s=0.0)
    with pytest.raises(ValueError, match="speed"):
        rendering.HumanViewer(env.model, env.data, speed=float("nan"))


def test_viewer_unavailable_reason_depends_on_display(monkeypatch) -> None:
    for var in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    if sys.platform.startswith("linux"):
        assert "needs a display" in rendering.viewer_unavailable_reason()
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert rendering.viewer_unavailable_reason() is None
