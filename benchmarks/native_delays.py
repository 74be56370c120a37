"""Whether MuJoCo's native actuator and sensor delays can carry the plant's δa, δs and δo.

Run: ``.venv/bin/python benchmarks/native_delays.py``. On a one-joint model stepped at the
env's 0.5 ms, it measures, for native delays of 0..4 steps:

- actuator ``delay``: which earlier ``ctrl`` the applied actuator force is (its lag in steps),
  and what it applies before that many steps have passed;
- sensor ``delay`` on ``jointpos``/``jointvel``: the lag of ``sensordata`` after ``mj_step``
  behind the state after the step (the instant the plant's q history records), in steps.

It prints one line per delay and the verdict the design notes quote (docs/design.md).
"""

from __future__ import annotations

import mujoco
import numpy as np

from fbmpc_gym.envs.plant_config import SIM_DT

_XML = """<mujoco><option timestep="{dt}" gravity="0 0 0"/><worldbody><body>
<joint name="j" type="hinge" axis="0 0 1"/><geom type="capsule" fromto="0 0 0 .3 0 0" size=".02" mass="1"/>
</body></worldbody>
<actuator><motor joint="j" delay="{delay}" nsample="{nsample}"/></actuator>
<sensor><jointpos joint="j" delay="{delay}" nsample="{nsample}"/>
<jointvel joint="j" delay="{delay}" nsample="{nsample}"/></sensor></mujoco>"""


def measure(steps: int, n: int = 40) -> dict[str, object]:
    """Lags (steps) of the native actuator and sensor delays of ``steps`` simulation steps."""
    xml = _XML.format(dt=SIM_DT, delay=steps * SIM_DT, nsample=steps + 2)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.ctrl[0] = 0.25  # the control held before the first step
    mujoco.mj_forward(model, data)
    controls = np.arange(1.0, n + 1.0)  # a distinct control per step
    applied, qpos, qvel, sensed = [], [], [], []
    for u in controls:
        data.ctrl[0] = u
        mujoco.mj_step(model, data)
        applied.append(data.actuator_force[0])
        qpos.append(data.qpos[0])
        qvel.append(data.qvel[0])
        sensed.append(data.sensordata[:2].copy())
    applied = np.array(applied)
    lags = {int(round(controls[k] - applied[k])) for k in range(n) if applied[k] in controls}
    early = sorted({float(v) for v in applied if v not in controls})
    sensed = np.array(sensed)
    # sensordata after step k against the state after step k - lag (qpos[-1]: the initial 0)
    states = np.array([[0.0, 0.0]] + [[p, v] for p, v in zip(qpos, qvel)])
    sensor_lags = [lag for lag in range(0, steps + 3)
                   if np.array_equal(sensed[lag + 2 :], states[2 + 1 : n + 1 - lag])]
    return {"actuator lag": sorted(lags), "before the lag": early, "sensor lag": sensor_lags}


def main() -> None:
    print(f"MuJoCo {mujoco.__version__}, timestep {SIM_DT} s")
    for steps in range(5):
        r = measure(steps)
        print(f"native delay {steps} steps: actuator applies ctrl of {r['actuator lag']} steps "
              f"before, first applies {r['before the lag']}; sensordata after mj_step lags the "
              f"state after the step by {r['sensor lag']} steps")


if __name__ == "__main__":
    main()
