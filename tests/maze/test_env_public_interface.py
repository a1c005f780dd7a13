"""The env's public control interface: its behaviour, and that code outside ``maze/`` uses
only it (no underscore attribute of the env is read or written there)."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from maze.env import K_MIN, PassiveMazeEnv, StepStats
from maze.native import load_kernel

ROOT = Path(__file__).resolve().parents[2]
#: Top-level folders not scanned: the env's own package, and what is not project source.
SKIP_TOP = {"maze", "build", "dist", "venv", "node_modules"}
#: Names that stand for an env: ``env``, ``envs``, ``env0``, ``tick_envs``, ``make_env`` ...
ENV_NAME = re.compile(r"^(?:\w+_)?envs?\d*$")
#: Functions that read or write an attribute given by name.
NAMED_ATTR_CALLS = {"getattr", "setattr", "hasattr", "delattr"}
NAMED_ATTR_METHODS = {"get_wrapper_attr", "set_wrapper_attr"}

NATIVE = [False] + ([True] if load_kernel() is not None else [])


# ----------------------------------------------------------------------------- the check
def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _name_of(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return node.attr
    return None


def _is_env(node: ast.expr, bound: set[str]) -> bool:
    """Whether an expression denotes an env (or the env class, or a module named env)."""
    if isinstance(node, ast.Name):
        return bool(ENV_NAME.match(node.id)) or node.id.endswith("Env") or node.id in bound
    if isinstance(node, ast.Attribute):
        return bool(ENV_NAME.match(node.attr)) or node.attr == "unwrapped"
    if isinstance(node, ast.Subscript):
        return _is_env(node.value, bound)
    if isinstance(node, ast.Call):
        name = _name_of(node.func)
        if name is None:
            return False
        # PassiveMazeEnv(...), make_env(...), gym.make(...) / gymnasium.make(...).
        return (
            name.endswith("Env")
            or bool(ENV_NAME.match(name))
            or (name == "make" and isinstance(node.func, ast.Attribute))
        )
    return False


def _iterates_envs(node: ast.expr, bound: set[str]) -> bool:
    """``envs``, ``envs.values()``: something whose items are envs."""
    if (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "values"
    ):
        return _is_env(node.func.value, bound)
    return _is_env(node, bound)


def _scope_nodes(scope: ast.AST) -> Iterator[ast.AST]:
    """The nodes of one scope: not those inside the functions defined in it."""
    todo = list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            todo.extend(ast.iter_child_nodes(node))


def _bind(target: ast.expr, value: ast.expr | None, bound: set[str], items: bool) -> None:
    if isinstance(target, ast.Name):
        if value is not None and (_iterates_envs(value, bound) if items else _is_env(value, bound)):
            bound.add(target.id)
    elif isinstance(target, (ast.Tuple, ast.List)) and isinstance(value, (ast.Tuple, ast.List)):
        for t, v in zip(target.elts, value.elts, strict=False):
            _bind(t, v, bound, items)


def _annotated_env(annotation: ast.expr | None) -> bool:
    """``PassiveMazeEnv``, ``gym.Env | None``, ``"PassiveMazeEnv"``: an env's annotation."""
    if annotation is None:
        return False
    for n in ast.walk(annotation):
        if isinstance(n, (ast.Name, ast.Attribute)) and _name_of(n).endswith("Env"):
            return True
        if isinstance(n, ast.Constant) and "Env" in str(n.value):
            return True
    return False


def _bindings(nodes: list[ast.AST], bound: set[str]) -> set[str]:
    """Names of one scope that hold an env (``ref = envs["python"]``, ``for e in envs``,
    ``e: PassiveMazeEnv``), to a fixed point; ``bound`` holds the enclosing scopes' ones."""
    bound = set(bound)
    while True:
        size = len(bound)
        for node in nodes:
            if isinstance(node, ast.Assign):
                for target in node.targets:
                    _bind(target, node.value, bound, items=False)
            elif isinstance(node, (ast.AnnAssign, ast.NamedExpr)):
                _bind(node.target, node.value, bound, items=False)
            elif isinstance(node, (ast.For, ast.AsyncFor, ast.comprehension)):
                _bind(node.target, node.iter, bound, items=True)
            elif isinstance(node, ast.withitem) and node.optional_vars is not None:
                _bind(node.optional_vars, node.context_expr, bound, items=False)
            elif isinstance(node, ast.arg) and _annotated_env(node.annotation):
                bound.add(node.arg)
        if len(bound) == size:
            return bound


def _named_private_access(call: ast.Call, bound: set[str]) -> bool:
    """``getattr(env, "_x")``, ``setattr(env, "_x", v)``, ``env.get_wrapper_attr("_x")``."""
    if _name_of(call.func) in NAMED_ATTR_CALLS and len(call.args) >= 2:
        subject, attr = call.args[0], call.args[1]
    elif (
        isinstance(call.func, ast.Attribute) and call.func.attr in NAMED_ATTR_METHODS and call.args
    ):
        subject, attr = call.func.value, call.args[0]
    else:
        return False
    return (
        isinstance(attr, ast.Constant)
        and isinstance(attr.value, str)
        and _is_private(attr.value)
        and _is_env(subject, bound)
    )


def env_private_accesses(source: str, filename: str = "<source>") -> list[str]:
    """``file:line: expression`` for every underscore attribute of an env read or written."""
    found: list[tuple[int, str]] = []

    def check(scope: ast.AST, outer: set[str]) -> None:
        nodes = list(_scope_nodes(scope))  # a function's parameters are among its nodes
        bound = _bindings(nodes, outer)
        for node in nodes:
            hit = False
            if isinstance(node, ast.Attribute):
                hit = _is_private(node.attr) and _is_env(node.value, bound)
            elif isinstance(node, ast.Call):
                hit = _named_private_access(node, bound)
            if hit:
                found.append((node.lineno, ast.unparse(node)))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                check(node, bound)

    check(ast.parse(source, filename=filename), set())
    return [f"{filename}:{line}: {text}" for line, text in sorted(found)]


def _project_files() -> Iterator[Path]:
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        parts = rel.parts
        if parts[0] in SKIP_TOP or any(
            p.startswith(".")
            or p == "__pycache__"
            or p.endswith(".egg-info")
            or p == "site-packages"
            for p in parts[:-1]
        ):
            continue
        yield path


def test_code_outside_maze_uses_only_the_public_interface():
    files = list(_project_files())
    names = {p.relative_to(ROOT).parts[0] for p in files}
    assert {"deploy", "services", "tests"} <= names  # the scan does see the project
    found = [
        hit
        for path in files
        for hit in env_private_accesses(path.read_text(), str(path.relative_to(ROOT)))
    ]
    assert not found, "private env attributes used outside maze/:\n" + "\n".join(found)


# Patterns of the kind the scan exists to catch, each with the number of hits it must give.
FLAGGED = {
    "self.env._run_ticks(self.commanded, 1)": 1,
    "env._x_des = env.data.site_xpos[0].copy()": 1,
    "g = core.env._gains.k_action": 1,
    "env._frame = motion_frame(a[:2], env._frame)": 2,
    "assert envs[0]._kernel is not None": 1,
    "x = PassiveMazeEnv()._observation()": 1,
    "x = gym.make('PassiveMaze-v0').unwrapped._gains": 1,
    "ref = tick_envs['python']\nref._x_des = 0": 1,
    "e = PassiveMazeEnv()\ne._steps": 1,
    "for e in tick_envs.values():\n    e._gains": 1,
    "y = [e._gains for e in envs]": 1,
    "with PassiveMazeEnv() as e:\n    e._x_des": 1,
    "def f(robot: PassiveMazeEnv):\n    return robot._gains": 1,
    "def f(robot: gym.Env | None):\n    return robot._gains": 1,
    "def f(robot: 'PassiveMazeEnv'):\n    return robot._gains": 1,
    "def f(env):\n    def g():\n        return env._gains\n    return g": 1,
    "getattr(env, '_gains')": 1,
    "setattr(self.env, '_x_des', 0)": 1,
    "env.get_wrapper_attr('_gains')": 1,
}
ALLOWED = [
    "env.gains.k_action",
    "env.run_ticks(1)",
    "env.__class__",
    "self._env_config._x",  # not an env, by its name
    "x = other()\nx._private",
    "def f(robot):\n    return robot._gains",
    "getattr(env, 'gains')",
    "env_config._secret",
]


@pytest.mark.parametrize("source", FLAGGED)
def test_the_scan_catches_private_access(source):
    assert len(env_private_accesses(source)) == FLAGGED[source], source


@pytest.mark.parametrize("source", ALLOWED)
def test_the_scan_allows_public_access(source):
    assert env_private_accesses(source) == []


def test_names_bound_in_one_function_do_not_leak_into_another():
    source = (
        "def a():\n    ref = envs['python']\n    return ref.model\n"
        "def b(ready):\n    ref = ready[0]\n    return ref._private\n"
    )
    assert env_private_accesses(source) == []


# ----------------------------------------------------------------------------- behaviour
ACTIONS = [
    np.array([0.03, 0.0, 1000, 300]),
    np.array([-0.03, 0.03, 300, 1000]),
    np.array([0.0, 0.0, 700, 500]),  # no displacement: the motion frame is kept
    np.array([0.05, -0.05, 2000, 10]),  # clipped
]


@pytest.mark.parametrize("native", NATIVE)
@pytest.mark.parametrize("config, mode", [("agnostic", "monitor"), ("eb6-ef5", "filter")])
def test_command_then_run_ticks_is_step(native, config, mode):
    envs = [
        PassiveMazeEnv(config, tank_mode=mode, trace=True, native_loop=native) for _ in range(2)
    ]
    for env in envs:
        env.reset(seed=3)
    stepper, driver = envs
    for a in ACTIONS:
        obs, _, terminated, _, info = stepper.step(a)
        gains = driver.command(a)
        assert driver.commanded_gains is gains
        stats = driver.run_ticks(driver.ticks_per_step)
        assert isinstance(stats, StepStats) and stats.ticks == info["ticks"]
        np.testing.assert_array_equal(driver.observation(), obs)
        np.testing.assert_array_equal(driver.data.qpos, stepper.data.qpos)
        np.testing.assert_array_equal(driver.data.qvel, stepper.data.qvel)
        np.testing.assert_array_equal(driver.setpoint, stepper.setpoint)
        assert driver.tank.energy == stepper.tank.energy == info["tank_energy"]
        assert driver.gains.k_action[:2] == tuple(info["stiffness"])
        assert (stats.force_max, stats.flow_min, stats.spring_work) == (
            info["force_max"],
            info["tank_flow_min"],
            info["spring_work"],
        )
        for key, v in info["trace"].items():
            np.testing.assert_array_equal(stats.trace[key], v)
        if terminated:
            break


def test_command_sets_the_setpoint_from_the_measured_tip():
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    tip = env.data.site_xpos[env.scene.tip_site].copy()
    gains = env.command([0.02, -0.01, 800, 400])
    np.testing.assert_allclose(env.setpoint, [tip[0] + 0.02, tip[1] - 0.01, env.layout.tip_z])
    assert gains.k_action[:2] == (800.0, 400.0)
    d = np.array([0.02, -0.01]) / np.hypot(0.02, 0.01)
    np.testing.assert_allclose(gains.frame[:2, 0], d)  # stiffness k1 along the displacement
    np.testing.assert_allclose(d @ gains.k_trans[:2, :2] @ d, 800.0)
    assert env.data.time == 0.0  # nothing advanced
    assert env.gains.k_action[:2] == (K_MIN, K_MIN)  # in force only after the ticks
    env.run_ticks(1)
    assert env.gains is gains  # monitor mode: applied at once


@pytest.mark.parametrize("native", NATIVE)
def test_hold_keeps_the_setpoint_and_never_raises_stiffness(native):
    env = PassiveMazeEnv("eb6-ef5", tank_mode="filter", native_loop=native)
    env.reset(seed=0)
    assert env.commanded_gains is env.gains  # reset holds its gains
    env.command([0.03, 0.0, 1000, 1000])
    env.run_ticks(5)
    x_des = env.setpoint.copy()
    in_force = env.gains
    assert env.hold() is in_force and env.commanded_gains is in_force
    for _ in range(30):
        env.run_ticks(1)
        assert env.gains.k_action[:2] == in_force.k_action[:2]
    np.testing.assert_array_equal(env.setpoint, x_des)


@pytest.mark.parametrize("native", NATIVE)
def test_hold_drops_a_stiffness_change_the_layer_holds_back(native):
    # A nearly empty tank: the layer keeps the softer stiffness in force rather than raise it.
    env = PassiveMazeEnv({"e_up": 0.01, "enforce": []}, tank_mode="filter", native_loop=native)
    env.reset(seed=0)
    env.command([0.03, 0.0, 300, 300])
    env.run_ticks(50)
    stiff = env.command([0.03, 0.0, 1000, 1000])
    env.run_ticks(1)
    assert env.gains is not stiff and env.gains.k_action[:2] == (300.0, 300.0)
    assert env.hold() is env.gains
    for _ in range(100):
        env.run_ticks(1)
        assert env.gains.k_action[:2] == (300.0, 300.0)


def test_set_setpoint_holds_the_tool_where_it_is():
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    tip = env.data.site_xpos[env.scene.tip_site].copy()
    env.set_setpoint(env.data.site_xpos[env.scene.tip_site])
    np.testing.assert_array_equal(env.setpoint, tip)
    env.run_ticks(50)
    np.testing.assert_allclose(env.data.site_xpos[env.scene.tip_site], tip, atol=1e-4)
    np.testing.assert_array_equal(env.setpoint, tip)  # a copy: the moving tip does not drag it
    for bad in ([0.0, 0.0], [0.0, np.nan, 0.0]):
        with pytest.raises(ValueError, match=r"setpoint=\[0\.0"):
            env.set_setpoint(bad)


def test_setpoint_is_read_only():
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.setpoint[0] = 1.0
    with pytest.raises(AttributeError):
        env.setpoint = np.zeros(3)
    with pytest.raises(AttributeError):
        env.gains = None


@pytest.mark.parametrize(
    "bad, shown",
    [
        ([np.nan, 0, 300, 300], "nan"),
        ([0, 0, np.inf, 300], "inf"),
        ([0, 0, 300], r"\[0, 0, 300\]"),
        ([[0, 0], [300, 300], [1, 1]], r"\[\[0, 0\], \[300, 300\], \[1, 1\]\]"),
    ],
)
def test_bad_actions_raise_naming_the_value_and_change_nothing(bad, shown):
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    x_des, gains = env.setpoint.copy(), env.commanded_gains
    with pytest.raises(ValueError, match=f"action=.*{shown}"):
        env.command(bad)
    np.testing.assert_array_equal(env.setpoint, x_des)
    assert env.commanded_gains is gains and env.data.time == 0.0


@pytest.mark.parametrize("n", [0, -1, 1.0, True, "5"])
def test_run_ticks_wants_a_positive_int(n):
    env = PassiveMazeEnv(native_loop=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"n={n!r}"):
        env.run_ticks(n)
    assert env.data.time == 0.0


def test_the_interface_wants_a_reset_first():
    env = PassiveMazeEnv(native_loop=False)
    assert env.gains is None and env.commanded_gains is None
    for call in (
        lambda: env.command([0, 0, 300, 300]),
        env.hold,
        lambda: env.run_ticks(1),
        lambda: env.set_setpoint([0, 0, 0]),
    ):
        with pytest.raises(RuntimeError, match="reset"):
            call()


def test_observation_reads_without_advancing():
    env = PassiveMazeEnv(native_loop=False)
    obs, _ = env.reset(seed=0)
    again = env.observation()
    assert again.dtype == np.float32 and again.shape == (9,) and again is not obs
    np.testing.assert_array_equal(again, obs)
    assert env.data.time == 0.0
