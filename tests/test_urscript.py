"""The mock controller's URScript interpreter, run by the controller one step at a time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.mock_robot.controller import MockController
from sim.mock_robot.kinematic import KinematicBackend


@pytest.fixture
def ctl() -> MockController:
    return MockController(KinematicBackend(), start_running=True)


def _run(ctl: MockController, text: str, steps: int = 50) -> list[str]:
    assert ctl.load_program(text, "test")
    for _ in range(steps):
        ctl.tick()
    return [m.text for m in ctl.messages if m.kind == "textmsg"]


def _errors(ctl: MockController) -> list[str]:
    return [m.text for m in ctl.messages if m.kind == "error"]


def test_values_lists_poses_and_scoping():
    ctl = MockController(KinematicBackend(), start_running=True)
    out = _run(ctl, """def prog():
  global counter = 0
  l = [1, 2, 3]
  p = p[0.1, 0.2, 0.3, 0, 0, 0]
  p[2] = 0.5
  def bump(n):
    counter = counter + n
    local tmp = n * 2
    return tmp
  end
  r = bump(3)
  copy = l
  copy[0] = 9
  textmsg("r=", r)
  textmsg("counter=", counter)
  textmsg(l[0], copy[0])
  textmsg(p)
  if r > 5 and not False:
    textmsg("big")
  elif r > 2:
    textmsg("mid")
  else:
    textmsg("small")
  end
end
""")
    assert out == ["r=6", "counter=3", "19", "p[0.1, 0.2, 0.5, 0.0, 0.0, 0.0]", "big"]
    assert not _errors(ctl)


def test_loops_break_continue_and_sync_take_one_step_each(ctl):
    out = _run(ctl, """def prog():
  i = 0
  n = 0
  while True:
    i = i + 1
    if i == 3:
      continue
    end
    if i > 5:
      break
    end
    n = n + 1
    sync()
  end
  textmsg(n)
end
""", steps=10)
    assert out == ["4"]
    # four sync() and the ending step: the program ran for five controller steps
    assert ctl.program is None


def test_threads_run_join_kill_and_critical_sections(ctl):
    out = _run(ctl, """def prog():
  global log = ""
  thread worker():
    k = 0
    while k < 3:
      log = str_cat(log, "w")
      k = k + 1
      sync()
    end
  end
  thread spinner():
    while True:
      sync()
    end
  end
  h = run worker()
  s = run spinner()
  enter_critical
  log = str_cat(log, "m")
  exit_critical
  join h
  kill s
  textmsg(log)
  textmsg(is_thread_running(s))
end
""")
    assert out[0].startswith("m") and out[0].count("w") == 3
    assert out[1] == "False"


def test_sleep_blocks_its_thread_for_controller_time(ctl):
    assert ctl.load_program("def prog():\n  sleep(0.1)\n  textmsg(\"woke\")\nend\n", "test")
    steps = 0
    while not any(m.text == "woke" for m in ctl.messages):
        ctl.tick()
        steps += 1
        assert steps < 200
    assert steps == pytest.approx(0.1 / ctl.period_s, abs=2)


def test_movej_blocks_for_the_motion_and_arrives(ctl):
    q0 = np.array(ctl.backend.state().q_rad)
    target = q0 + np.array([0.3, 0, 0, 0, 0, 0])
    text = f"def prog():\n  movej({target.tolist()}, a=1.0, v=0.5)\n  textmsg(\"done\")\nend\n"
    assert ctl.load_program(text, "test")
    steps = 0
    while not any(m.text == "done" for m in ctl.messages):
        ctl.tick()
        steps += 1
        assert steps < 2000
    # a trapezoid of 0.3 rad at 0.5 rad/s, 1.0 rad/s²: 0.3/0.5 + 0.5/1.0 = 1.1 s
    assert steps * ctl.period_s == pytest.approx(1.1, abs=0.05)
    assert np.allclose(ctl.backend.state().q_rad, target, atol=1e-3)


def test_pose_functions_agree_with_each_other(ctl):
    out = _run(ctl, """def prog():
  a = p[0.1, 0.2, 0.3, 0.1, -0.2, 0.3]
  b = p[0.05, -0.1, 0.2, -0.3, 0.2, 0.1]
  c = pose_trans(a, pose_trans(pose_inv(a), b))
  textmsg(norm([c[0] - b[0], c[1] - b[1], c[2] - b[2]]) < 1e-9)
  q = get_inverse_kin(get_forward_kin(get_actual_joint_positions()))
  textmsg(pose_dist(get_forward_kin(q), get_actual_tcp_pose()) < 1e-6)
  textmsg(sqrt(16) + sin(0) + cos(0))
end
""")
    assert out == ["True", "True", "5.0"]


def test_registers_and_digital_outputs(ctl):
    ctl.write_inputs({"input_int_register_24": 41, "input_double_register_24": 0.5})
    _run(ctl, """def prog():
  write_output_integer_register(24, read_input_integer_register(24) + 1)
  write_output_float_register(24, read_input_float_register(24) * 2)
  set_standard_digital_out(5, True)
  set_tool_digital_out(1, True)
end
""")
    snap = ctl.tick().values
    assert snap["output_int_register_24"] == 42 and snap["output_double_register_24"] == 1.0
    bits = snap["actual_digital_output_bits"]
    assert bits >> 5 & 1 and bits >> 17 & 1


def test_a_syntax_error_keeps_the_program_from_starting(ctl):
    assert not ctl.load_program("def prog():\n  x = (1 + \n  textmsg(x)\nend\n", "test")
    assert ctl.program is None
    (error,) = _errors(ctl)
    assert error.startswith("Syntax error on line")


def test_an_unknown_name_is_a_compile_error(ctl):
    assert not ctl.load_program("def prog():\n  textmsg(undefined_variable)\nend\n", "test")
    (error,) = _errors(ctl)
    assert error.startswith("Compile error on line 2:") and "undefined_variable" in error


def test_an_unimplemented_builtin_stops_the_program_when_reached(ctl):
    text = (
        "def prog():\n  textmsg(\"before\")\n  sync()\n"
        "  force_mode(p[0,0,0,0,0,0], [0,0,1,0,0,0], [0,0,1,0,0,0], 2, [1,1,1,1,1,1])\n"
        "  textmsg(\"after\")\nend\n"
    )
    out = _run(ctl, text, steps=10)
    assert out == ["before"]
    (error,) = _errors(ctl)
    assert error.startswith("Runtime error on line 4:") and "force_mode() is not implemented" in error
    assert ctl.program is None


def test_a_runtime_error_stops_the_program_and_the_arm(ctl):
    out = _run(ctl, """def prog():
  speedj([0.3, 0, 0, 0, 0, 0], 2.0, 0)
end
""", steps=1)
    assert out == []
    text = "def prog():\n  speedj([0.3, 0, 0, 0, 0, 0], 2.0, 0.5)\n  l = [1, 2]\n  textmsg(l[5])\nend\n"
    _run(ctl, text, steps=400)
    assert any("index 5 out of range" in e for e in _errors(ctl))
    assert max(abs(v) for v in ctl.backend.state().qd_rad_s) < 1e-6


def test_an_infinite_loop_without_sync_is_a_runtime_error(ctl):
    _run(ctl, "def prog():\n  x = 0\n  while True:\n    x = x + 1\n  end\nend\n", steps=3)
    assert any("without using physical time" in e for e in _errors(ctl))
    assert ctl.program is None


def test_math_builtins():
    ctl = MockController(KinematicBackend(), start_running=True)
    out = _run(ctl, """def prog():
  textmsg(floor(2.7), ceil(2.1))
  textmsg(atan2(1, 1) * 4)
  textmsg(d2r(180))
end
""")
    assert out[0] == "23"
    assert float(out[1]) == pytest.approx(math.pi, abs=1e-5)
    assert float(out[2]) == pytest.approx(math.pi, abs=1e-5)
