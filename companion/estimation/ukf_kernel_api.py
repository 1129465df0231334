"""How the filter finds its compiled IMU interval (ukf_kernel), without importing numba.

The kernel is compiled ahead of time by numba (``numba.pycc``) into an ordinary extension module in the
service's cache directory, once per machine and kernel version: the service process then imports a
0.7 MB library in a millisecond and never loads numba or LLVM (which would add about 100 MB of resident
memory and 0.45 s of start-up). The compilation runs in a child process (about 6 s here; it needs a C
compiler and Python's headers), in the background for the service: its filter runs the numpy steps
until the module is there, and they agree with it to 1e-9.

Where that cannot be built, numba's just-in-time compilation in the process is the fallback (its own
cache: NUMBA_CACHE_DIR), and where numba does not run at all, the numpy steps. ``KernelLoader`` says which
and why. A build that failed or timed out leaves ``NAME.failed`` beside where the module would be, so that later
processes go straight to the fallback instead of compiling again (a Pi would otherwise start a
15-minute build at every start); it is tried again once the record is RETRY_FAILED_BUILD_S old (a
failure may have been passing: memory, a full disk, a package being upgraded), or at once when the file is
deleted; a new kernel, numpy or numba has a new name and is tried afresh.

Cache directory: ``$CACHE_DIRECTORY`` (systemd's CacheDirectory=), else ``$XDG_CACHE_HOME/companion-wind``,
else ``~/.cache/companion-wind``.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path

from companion.estimation.ukf_kernel_slots import SIGNATURE
from companion.os_thread import name_this_thread

# what the compiled module is made of: the kernel, the rotations it calls, and the slot constants it compiles
# in (issue 25, point 14: a module built before a slot moved read wrong slots)
SOURCES = (Path(__file__).with_name("ukf_kernel.py"), Path(__file__).parents[1] / "model" / "so3.py",
           Path(__file__).with_name("ukf_kernel_slots.py"))
BUILD_TIMEOUT_S = 900.0
RETRY_FAILED_BUILD_S = 86400.0  # a failed build is tried again after a day


def cache_dir() -> Path:
    if os.environ.get("CACHE_DIRECTORY"):  # systemd: the first of the unit's CacheDirectory= entries
        return Path(os.environ["CACHE_DIRECTORY"].split(":")[0])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "companion-wind"


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "none"


def module_name() -> str:
    """The compiled module's name: a digest of its sources and of what it is built with, so that a changed
    kernel, numpy or numba is compiled anew instead of loading a stale library."""
    key = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES) + SIGNATURE.encode())
    key.update(f"{_version('numpy')} {_version('numba')} {sys.implementation.cache_tag}".encode())
    return f"ukf_kernel_aot_{key.hexdigest()[:16]}"


def module_path(directory: Path, name: str) -> Path:
    return directory / (name + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))


def _import(path: Path, name: str):
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, str(path), loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def build(directory: Path, name: str) -> Path:
    """Compile the module into ``directory`` in a child process (``python -m companion.estimation.ukf_kernel
    --aot``); the library appears there whole or not at all. RuntimeError, with the child's last words,
    where it fails."""
    directory.mkdir(parents=True, exist_ok=True)
    try:
        out = subprocess.run([sys.executable, "-m", "companion.estimation.ukf_kernel", "--aot", str(directory),
                              name], capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:  # remembered as a failure (the caller), not tried at every start
        raise RuntimeError(f"the ahead-of-time build timed out after {BUILD_TIMEOUT_S:.0f} s") from exc
    path = module_path(directory, name)
    if out.returncode != 0 or not path.exists():
        tail = (out.stderr or out.stdout).strip().splitlines()[-1:] or [f"exit code {out.returncode}"]
        raise RuntimeError(f"the ahead-of-time build failed: {tail[0]}")
    return path


class KernelLoader:
    """The compiled IMU interval, found or built once per process: on first use, or in a background
    thread (the service: neither start-up nor the link waits for it). ``function`` is the kernel, or None
    (the numpy steps run), and ``kinematic`` the kinematic model's; ``how``: "loaded" (the cached
    module), "built" (compiled now, ahead of time), "jit" (numba in the process), or None; ``error``: why
    not ahead of time, or why not at all."""

    def __init__(self, aot: bool = True, directory: Path | None = None):
        self.aot = aot
        self.directory = directory
        self.function = None
        self.kinematic = None  # the kinematic model's interval (the identification's INS), from the same module
        self.how: str | None = None
        self.path: Path | None = None
        self.error: str | None = None
        self.seconds: float | None = None
        self.done = False
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def pending(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def load(self):
        with self._lock:
            if not self.done:
                t0 = time.perf_counter()
                try:
                    self._find()
                finally:
                    self.seconds = time.perf_counter() - t0
                    self.done = True
            return self.function

    def _find(self) -> None:
        if self.aot:
            try:
                directory = self.directory or cache_dir()
                name = module_name()
                path = module_path(directory, name)
                failed = directory / f"{name}.failed"
                how = "loaded"
                if not path.exists():
                    if failed.exists() and time.time() - failed.stat().st_mtime < RETRY_FAILED_BUILD_S:
                        # built and failed before, with this kernel, numba and numpy: not again for a while
                        raise RuntimeError(f"the ahead-of-time build failed before ({failed}: "
                                           f"{failed.read_text().strip()}); it is tried again a day after, "
                                           "or at once if that file is deleted")
                    try:
                        path, how = build(directory, name), "built"
                    except RuntimeError as exc:
                        failed.write_text(f"{exc}\n")
                        raise
                module = _import(path, name)
                self.function, self.kinematic, self.how, self.path = (module.imu_interval,
                                                                      module.kinematic_interval, how, path)
                return
            except Exception as exc:  # noqa: BLE001 - any failure leaves the fallbacks
                self.error = f"{type(exc).__name__}: {exc}"
        try:
            from companion.estimation import ukf_kernel

            ukf_kernel.warm_up()
            self.function, self.kinematic, self.how = ukf_kernel.imu_interval, ukf_kernel.kinematic_interval, "jit"
        except Exception as exc:  # noqa: BLE001 - numba not installed, or its JIT refused (W^X)
            self.error = "; ".join(filter(None, [self.error, f"{type(exc).__name__}: {exc}"]))

    def load_in_background(self, done=None) -> None:
        """Start loading in a thread (once); ``done()`` is called from that thread when it has finished."""
        with self._lock:
            if self._thread is not None or self.done:
                return

            def work():
                name_this_thread()
                self.load()
                if done is not None:
                    done()

            self._thread = threading.Thread(target=work, name="ukf-kernel", daemon=True)
            self._thread.start()

    def describe(self) -> str:
        if self.function is None:
            return f"the numpy steps (no compiled kernel: {self.error})"
        if self.how == "jit":
            return (f"compiled by numba in the process in {self.seconds:.1f} s (about 100 MB more memory; "
                    f"not ahead of time: {self.error})")
        verb = "loaded" if self.how == "loaded" else "compiled ahead of time"
        return f"{verb} in {self.seconds:.2f} s ({self.path})"


KERNEL = KernelLoader()
