"""The MuJoCo C deployment loop: build and run `guidedog_deploy` (the C sources beside this file).

    python -m mjx_guidedog.deploy build [--out DIR] [--asan]
    python -m mjx_guidedog.deploy run --export DIR [--steps 600] [--start-phase S]
                                      [--gait FILE [--mass KG]] [--csv out.csv] [-- C flags...]

The program (guidedog_deploy.c, gd_json.c, gd_sha256.c; see the header of guidedog_deploy.c) links
only against the libmujoco shared library and headers inside the installed `mujoco` wheel
(REFERENCE §10): -I<site>/mujoco/include -L<site>/mujoco -l:libmujoco.so.<version>
-Wl,-rpath,<site>/mujoco. `build` compiles it with the system compiler ($CC, else cc, else gcc)
into a per-user cache directory keyed by the sources, flags, compiler and MuJoCo version (or into
--out), writing under a temporary name and renaming, so concurrent builds never see half a binary.

This module needs neither JAX nor the training code: only the standard library (and `mujoco` to
find the library).
"""

from __future__ import annotations

import csv
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from ..errors import GuidedogInputError

SOURCE_DIR = Path(__file__).resolve().parent
SOURCES = ("guidedog_deploy.c", "gd_json.c", "gd_sha256.c")
HEADERS = ("gd_json.h", "gd_sha256.h")
BINARY = "guidedog_deploy"
# -ffp-contract=off: no fused multiply-adds, so the loop computes the same on every x86/ARM build
CFLAGS = ("-O2", "-std=c11", "-Wall", "-Wextra", "-ffp-contract=off")
ASAN_CFLAGS = ("-O1", "-g", "-std=c11", "-Wall", "-Wextra", "-ffp-contract=off", "-fno-omit-frame-pointer",
               "-fsanitize=address,undefined", "-fno-sanitize-recover=undefined")


def mujoco_paths() -> dict:
    """{'dir', 'include', 'lib' (file name), 'version'} of the installed mujoco wheel."""
    try:
        import mujoco
    except ImportError as e:  # pragma: no cover - mujoco is a dependency
        raise GuidedogInputError("mujoco", f"the mujoco package is not importable ({e})") from None
    d = Path(mujoco.__file__).resolve().parent
    version = mujoco.mj_versionString()
    inc = d / "include"
    if not (inc / "mujoco" / "mujoco.h").is_file():
        raise GuidedogInputError(d, "the mujoco wheel has no include/mujoco/mujoco.h (need mujoco >= 4 with its C headers)")
    lib = d / f"libmujoco.so.{version}"
    if not lib.is_file():
        libs = sorted(d.glob("libmujoco.so*"))
        if not libs:
            raise GuidedogInputError(d, "the mujoco wheel holds no libmujoco.so*")
        lib = libs[-1]
    return {"dir": d, "include": inc, "lib": lib.name, "version": version}


def find_compiler(cc: str | None = None) -> str:
    for cand in ([cc] if cc else []) + [os.environ.get("CC"), "cc", "gcc"]:
        if cand and shutil.which(cand):
            return shutil.which(cand)
    raise GuidedogInputError("cc", "no C compiler found (install gcc or set CC)")


def cache_dir() -> Path:
    env = os.environ.get("MJX_GUIDEDOG_CACHE")
    if env:
        return Path(env) / "deploy"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mjx_guidedog" / "deploy"


def compile_command(cc: str, out: Path, sanitize: bool = False) -> list[str]:
    mj = mujoco_paths()
    flags = ASAN_CFLAGS if sanitize else CFLAGS
    return [cc, *flags, f"-I{mj['include']}", *(str(SOURCE_DIR / s) for s in SOURCES), "-o", str(out),
            f"-L{mj['dir']}", f"-l:{mj['lib']}", f"-Wl,-rpath,{mj['dir']}", "-lm"]


def _build_key(cc: str, sanitize: bool) -> str:
    h = hashlib.sha256()
    for name in SOURCES + HEADERS:
        h.update(name.encode() + b"\0" + (SOURCE_DIR / name).read_bytes())
    mj = mujoco_paths()
    h.update(repr((cc, sanitize, CFLAGS, ASAN_CFLAGS, str(mj["dir"]), mj["lib"], mj["version"])).encode())
    try:
        h.update(subprocess.run([cc, "--version"], capture_output=True, timeout=30).stdout)
    except (OSError, subprocess.SubprocessError):
        pass
    return h.hexdigest()[:16]


def build(out: str | os.PathLike | None = None, sanitize: bool = False, cc: str | None = None,
          force: bool = False) -> Path:
    """Compile guidedog_deploy; returns the binary's path (cached: a second call is free)."""
    cc = find_compiler(cc)
    name = BINARY + ("-asan" if sanitize else "")
    if out is not None:
        target_dir = Path(out)
    else:
        target_dir = cache_dir() / _build_key(cc, sanitize)
    target = target_dir / name
    if target.is_file() and os.access(target, os.X_OK) and not force and out is None:
        return target
    target_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=target_dir)
    os.close(fd)
    try:
        cmd = compile_command(cc, Path(tmp), sanitize)
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            msg = (r.stderr or r.stdout).strip()
            raise BuildError(f"compiling {BINARY} failed ({' '.join(cmd)}):\n{msg}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


class BuildError(RuntimeError):
    """The C compiler rejected the sources or lacks a requested feature (e.g. AddressSanitizer)."""


def subject_mass(gait_file: str | os.PathLike) -> float | None:
    """The person's mass (kg) from subjects.csv beside a gait_data recording (id = file stem)."""
    p = Path(gait_file)
    table = p.parent / "subjects.csv"
    if not table.is_file():
        return None
    with open(table, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("id", "").strip() == p.stem:
                try:
                    return float(row["mass_kg"])
                except (KeyError, ValueError):
                    return None
    return None


def run_args(export: str | os.PathLike, steps: int | None = None, start_phase: float | None = None,
             gait: str | os.PathLike | None = None, mass: float | None = None, csv_out=None,
             extra: list[str] | tuple = ()) -> list[str]:
    args = ["--export", str(export)]
    if steps is not None:
        args += ["--steps", str(int(steps))]
    if start_phase is not None:
        args += ["--start-phase", repr(float(start_phase))]
    if gait is not None:
        args += ["--gait", str(gait)]
        if mass is None:
            mass = subject_mass(gait)
        if mass is not None:
            args += ["--mass", repr(float(mass))]
    if csv_out is not None:
        args += ["--csv", str(csv_out)]
    return args + list(extra)


def run(export, binary: str | os.PathLike | None = None, capture: bool = True, **kw) -> subprocess.CompletedProcess:
    """Run the loop (building it first if needed); keyword arguments as `run_args`."""
    binary = Path(binary) if binary is not None else build()
    return subprocess.run([str(binary), *run_args(export, **kw)], capture_output=capture, text=True)
