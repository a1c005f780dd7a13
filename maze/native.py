"""Optional native tick loop: ``kernel.c`` compiled against the MuJoCo library that the
``mujoco`` package ships, loaded with ctypes.

The kernel runs the same impedance law, tank and constraint checks as the Python loop of
:class:`maze.ticks.TickLoop` (the reference; tests hold both equal), but without
returning to Python per tick. It is built on first use with the system C compiler into a cache
directory (``$PASSIVE_RL_CACHE`` or ``~/.cache/passive-rl``); where no compiler is found the
environment silently uses the Python loop. ``PASSIVE_RL_NATIVE=0`` disables it.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import mujoco

_SOURCE = Path(__file__).with_name("kernel.c")
_D = ctypes.c_double
_I = ctypes.c_int
_P = ctypes.POINTER(ctypes.c_double)


class Kernel(ctypes.Structure):
    """Mirror of ``Kernel`` in kernel.c (field order matters)."""

    _fields_ = [
        ("energy", _D),
        ("e_up", _D),
        ("e_low", _D),
        ("edot_low", _D),
        ("filter", _I),
        ("k6c", _D * 36),
        ("d6c", _D * 36),
        ("k6h", _D * 36),
        ("d6h", _D * 36),
        ("same", _I),
        ("nd", _D * 49),
        ("x_des", _D * 3),
        ("rd", _D * 9),
        ("torque_limit", _D * 7),
        ("force_limit2", _D),
        ("enforce_f", _I),
        ("enforce_t", _I),
        ("enforce_q", _I),
        ("tip", _I),
        ("tool_body", _I),
        ("ft_site", _I),
        ("force_adr", _I),
        ("tool_mass", _D),
        ("dt", _D),
        ("force_max2", _D),
        ("flow_min", _D),
        ("alpha_min", _D),
        ("work", _D),
        ("interventions", _I),
        ("ticks", _I),
        ("viol_f", _I),
        ("viol_t", _I),
        ("viol_q", _I),
        ("switched", _I),
        ("last_alpha", _D),
        ("last_alpha_flow", _D),
        ("last_flow", _D),
        ("last_hold", _I),
        ("last_budget", _I),
        ("last_flowv", _I),
        ("last_intervened", _I),
        ("tr_qvel", _P),
        ("tr_tau", _P),
        ("tr_energy", _P),
        ("tr_power", _P),
        ("tr_alpha", _P),
        ("overflow", _D),
    ]


def _mujoco_dir() -> Path:
    return Path(mujoco.__file__).parent


def _library_file() -> Path | None:
    libs = sorted(_mujoco_dir().glob("libmujoco.so*")) + sorted(
        _mujoco_dir().glob("libmujoco*.dylib")
    )
    return libs[0] if libs else None


def _cache_dir() -> Path:
    return Path(os.environ.get("PASSIVE_RL_CACHE", Path.home() / ".cache" / "passive-rl"))


@lru_cache(maxsize=1)
def load_kernel() -> ctypes.CDLL | None:
    """The compiled kernel, building it if needed; None where it cannot be had."""
    if os.environ.get("PASSIVE_RL_NATIVE", "1") == "0":
        return None
    lib = _library_file()
    include = _mujoco_dir() / "include"
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if lib is None or not include.is_dir() or cc is None:
        return None
    src = _SOURCE.read_bytes()
    key = hashlib.sha256(src + mujoco.__version__.encode() + str(lib).encode()).hexdigest()[:16]
    out = _cache_dir() / f"maze_kernel_{key}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            tmp_out = Path(tmp) / out.name
            cmd = [
                cc,
                "-O2",
                "-shared",
                "-fPIC",
                "-o",
                str(tmp_out),
                str(_SOURCE),
                f"-I{include}",
                str(lib),
                f"-Wl,-rpath,{lib.parent}",
                "-lm",
            ]
            try:
                subprocess.run(cmd, check=True, capture_output=True, timeout=120)
            except (subprocess.SubprocessError, OSError):
                return None
            os.replace(tmp_out, out)  # atomic: concurrent builders never see half a file
    try:
        so = ctypes.CDLL(str(out))
    except OSError:
        return None
    so.run_ticks.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.POINTER(Kernel), _I]
    so.run_ticks.restype = _I
    return so
