"""The compiled parts of the control step: C sources, their build and their cache.

`load(name, functions)` compiles ``name.c`` of this folder together with the C that CasADi
generates for ``functions`` (the model's formulas, written once in Python), into one shared
library per machine, and loads it with ctypes. The library is cached under
``~/.cache/mars-flightstack`` (``$XDG_CACHE_HOME``) by a hash of everything that goes into it: the
sources, the generated code, the compiler's flags and this CPU's instruction set (the code is built
for the CPU it runs on, so a cache shared between different machines never hands one another's
instructions). A build takes a few seconds, once; concurrent processes never load a half-written
file.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

HERE = Path(__file__).resolve().parent
CFLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-std=gnu11", "-fno-math-errno",
          "-fassociative-math", "-fno-signed-zeros", "-fno-trapping-math", "-ffp-contract=fast")


class BuildError(RuntimeError):
    """The compiled control step could not be built (no C compiler, or it failed)."""


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mars-flightstack"


def _cpu_signature() -> str:
    """This CPU's model and instruction-set flags (``-march=native`` depends on them)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return os.uname().machine
    keep = [ln for ln in text.splitlines()
            if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


def _compiler() -> str:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    raise BuildError("the compiled control step needs a C compiler (cc, gcc or clang; or $CC); "
                     "the reference implementation runs without one (--apc reference)")


def generate(functions: list[ca.Function], stem: str) -> tuple[str, str]:
    """CasADi's C and header for ``functions`` (one file, shared helpers static)."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{stem}.c", {"with_header": True, "casadi_int": "long long int"})
        for fn in functions:
            gen.add(fn)
        gen.generate(tmp + os.sep)
        return (Path(tmp) / f"{stem}.c").read_text(), (Path(tmp) / f"{stem}.h").read_text()


def build(stem: str, sources: dict[str, str]) -> Path:
    """The shared library of ``sources`` (file name -> text; the ``.c`` files are compiled, the
    rest are headers beside them), built once per machine and cached; its path."""
    cc = _compiler()
    key = hashlib.sha256("\0".join(
        [*(f"{n}\0{t}" for n, t in sorted(sources.items())), " ".join(CFLAGS), cc,
         _cpu_signature(), ca.__version__]).encode()).hexdigest()[:16]
    folder = cache_dir()
    lib = folder / f"{stem}_{key}.so"
    if lib.exists():
        return lib
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        t = Path(tmp)
        for n, text in sources.items():
            (t / n).write_text(text)
        out = t / "lib.so"
        cmd = [cc, *CFLAGS, "-o", str(out), *sorted(n for n in sources if n.endswith(".c")),
               "-lm"]
        done = subprocess.run(cmd, cwd=t, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise BuildError(f"building {stem} failed ({' '.join(cmd)}):\n{done.stderr[-2000:]}")
        out.replace(lib)  # atomic: a concurrent process sees the whole file or none
    return lib


def load(name: str, functions: list[ca.Function] = (), model_stem: str = "") -> ctypes.CDLL:
    """Build (once) and load this folder's ``name.c``, with the C that CasADi generates for
    ``functions`` as ``model_stem.c`` (and its header) beside it."""
    sources = {f"{name}.c": (HERE / f"{name}.c").read_text()}
    if functions:
        model_c, model_h = generate(list(functions), model_stem)
        sources[f"{model_stem}.c"] = model_c
        sources[f"{model_stem}.h"] = model_h
    return ctypes.CDLL(str(build(name, sources)))
