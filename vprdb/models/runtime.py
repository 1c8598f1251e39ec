"""Fixed-size networks run by an inference runtime: exported once to ONNX, cached, compiled per input size.

Why: on a 2-core x86_64 CPU at 640x480, eager PyTorch spends several times longer than OpenVINO (f32) or
ONNX Runtime in the same convolutions (EfficientNet-Lite0 to stride 16 and the XFeat backbone), and the
outputs agree to ~1e-4. A network is traced with `torch.onnx.export` (opset 17) for each input size it
meets, the file cached under `cache_dir()` by a hash of the weights, the size and the exporter, and
loaded by the runtime the caller names. Without the runtime package, or when an export or a compile
fails, or the compiled network disagrees with PyTorch, it warns once and runs the module eagerly.

A passed check against PyTorch is remembered beside the cached file, keyed by what could change the
answer: the file's bytes, the runtime's version and the code of every layer class (their source and
their packages' versions). Checking costs an eager forward pass, seconds at a process's start, so a
command that starts often (an ingest of a few frames) pays it once per change, not once per run.

OpenVINO runs in f32 (its bf16 default on AMX CPUs is ~3x faster but ~4% off on EfficientNet-Lite).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import importlib.util
import inspect
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ..errors import VprdbError

RUNTIMES = ("auto", "openvino", "onnxruntime", "torch")
OPSET = 17
# Part of every cache key: a new torch, opset or graph convention invalidates the exported files. A changed
# network behind the same weights (a new kornia, an edited layer) is caught by the check against PyTorch,
# which a new package version or layer source makes run again (`code_fingerprint`).
EXPORTER = f"torch-{torch.__version__}-opset{OPSET}-v1"
# The compiled network must reproduce PyTorch on a probe input within this share of the output's range.
AGREEMENT = 1e-3

Run = Callable[[np.ndarray], list[np.ndarray]]
# torch's exporter keeps global state: two threads exporting at once make one of them fail.
_EXPORT_LOCK = threading.Lock()


def cache_dir() -> Path:
    """$VPRDB_CACHE, else $XDG_CACHE_HOME/vprdb, else ~/.cache/vprdb: where exported networks are kept."""
    if os.environ.get("VPRDB_CACHE"):
        return Path(os.environ["VPRDB_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "vprdb"


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes: the cache key follows the weights, not their path."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@functools.cache
def _distributions() -> dict[str, list[str]]:
    """Top-level import name -> the distributions providing it (a scan of every installed package)."""
    return importlib.metadata.packages_distributions()


@functools.cache
def package_version(top: str) -> str:
    """The version of the package imported as `top`: its `__version__`, its distribution's of the same
    name, else those of the distributions providing it ("" when none is known)."""
    version = getattr(sys.modules.get(top), "__version__", None)
    if isinstance(version, str):
        return version
    versions = []
    for name in [top, *_distributions().get(top, [])]:
        try:
            versions.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            continue
        if name == top:
            break
    return ",".join(versions)


def code_fingerprint(module: torch.nn.Module) -> str:
    """sha256 over the source files and package versions of every layer class in `module`."""
    digest = hashlib.sha256()
    for cls in sorted({type(m) for m in module.modules()}, key=lambda c: f"{c.__module__}.{c.__qualname__}"):
        top = cls.__module__.split(".")[0]
        digest.update(f"{cls.__module__}.{cls.__qualname__}|{package_version(top)}".encode())
        # a class without a readable source file (a builtin): its name and version stand for it
        with contextlib.suppress(TypeError, OSError):
            digest.update(Path(inspect.getsourcefile(cls) or "").read_bytes())
    return digest.hexdigest()


def runtime_version(runtime: str) -> str:
    """The installed version of a runtime's package ("" when unknown)."""
    try:
        return importlib.metadata.version(runtime)
    except importlib.metadata.PackageNotFoundError:
        return ""


def resolve_runtime(runtime: str) -> str:
    """The runtime to use for a `runtime` setting: "auto" is OpenVINO, else ONNX Runtime, else torch."""
    if runtime not in RUNTIMES:
        raise VprdbError(f"unknown runtime {runtime!r}; known: {', '.join(RUNTIMES)}")
    if runtime == "torch":
        return runtime
    for name, module in (("openvino", "openvino"), ("onnxruntime", "onnxruntime")):
        if runtime in ("auto", name) and _importable(module) and _importable("onnx"):
            return name
    return "torch"


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a module blocked in sys.modules (None) raises ValueError
        return False


def export_onnx(module: torch.nn.Module, example: torch.Tensor, path: Path) -> None:
    """Trace `module` at the example's size into an ONNX file, atomically: temp file, then rename.

    Processes exporting the same file at once each rename a complete file of their own over it.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".tmp")
    os.close(fd)
    try:
        with _EXPORT_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
            torch.onnx.export(module, (example,), tmp, opset_version=OPSET, dynamo=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError):
        return None


def _write_atomically(path: Path, text: str) -> None:
    """Write `text` to `path` through a temp file; a cache that cannot be written only costs a re-check."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def load_openvino(path: Path, threads: int) -> Run:
    """An OpenVINO CPU network in f32, one infer request per calling thread (a request is not shareable)."""
    import openvino as ov

    # CACHE_DIR keeps OpenVINO's compiled blob (a later process loads it 2-3x faster than it compiles).
    # The model is read first: a blob is then keyed by the graph and weights, where one compiled from a
    # path is keyed by the path and would outlive a re-export of different content.
    config = {
        "INFERENCE_NUM_THREADS": threads,
        "INFERENCE_PRECISION_HINT": "f32",
        "PERFORMANCE_HINT": "LATENCY",
        "CACHE_DIR": str(path.parent / "openvino"),
    }
    core = ov.Core()
    compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
    local = threading.local()

    def run(x: np.ndarray) -> list[np.ndarray]:
        if not hasattr(local, "request"):
            local.request = compiled.create_infer_request()
        local.request.infer({0: x})
        return [local.request.get_output_tensor(i).data.copy() for i in range(len(compiled.outputs))]

    return run


def load_onnxruntime(path: Path, threads: int) -> Run:
    """An ONNX Runtime CPU session (`run` is thread-safe)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda x: session.run(None, {name: x})


LOADERS: dict[str, Callable[[Path, int], Run]] = {"openvino": load_openvino, "onnxruntime": load_onnxruntime}


class CompiledNetwork:
    """`net(x) -> tuple of tensors`, the outputs of `module(x)`, run by `runtime` once compiled for x's size.

    Inputs are float32 CPU tensors; each new size exports (or reads from the cache) and compiles once.
    """

    def __init__(self, module: torch.nn.Module, name: str, weights: Path, runtime: str = "auto") -> None:
        self.module = module.eval()
        self.name = name
        self.runtime = resolve_runtime(runtime)
        if runtime != "torch" and self.runtime == "torch":
            wanted = "openvino or onnxruntime" if runtime == "auto" else runtime
            self._fall_back(f"{wanted} (with onnx) is not installed")
        self._weights = weights
        self._digest: str | None = None
        self._runs: dict[tuple[int, ...], Run] = {}
        self._lock = threading.Lock()

    def cache_path(self, shape: tuple[int, ...]) -> Path:
        """The cached ONNX file of this network at input `shape`."""
        if self._digest is None:
            self._digest = file_digest(self._weights)
        graph = f"{self.name}|{type(self.module).__qualname__}|{self._digest}|{shape}|{EXPORTER}"
        key = hashlib.sha256(graph.encode()).hexdigest()[:20]
        return cache_dir() / "onnx" / f"{self.name}-{'x'.join(map(str, shape))}-{key}.onnx"

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.runtime != "torch" and x.device.type == "cpu" and x.dtype == torch.float32:
            shape = tuple(x.shape)
            run = self._runs.get(shape) or self._compile(shape)
            if run is not None:
                return tuple(torch.from_numpy(out) for out in run(np.ascontiguousarray(x.numpy())))
        return self._eager(x)

    def _eager(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        with torch.inference_mode():
            out = self.module(x)
        return (out,) if isinstance(out, torch.Tensor) else tuple(out)

    def _compile(self, shape: tuple[int, ...]) -> Run | None:
        with self._lock:
            if shape in self._runs or self.runtime == "torch":
                return self._runs.get(shape)
            try:
                run = self._load(shape)
            except Exception as exc:  # an exporter or runtime failure of any type: run eagerly instead
                self._fall_back(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
                return None
            self._runs[shape] = run
            return run

    def _load(self, shape: tuple[int, ...]) -> Run:
        """Read the cached file, exporting it when absent or unreadable, and check it against PyTorch."""
        path = self.cache_path(shape)
        probe = torch.rand(shape, generator=torch.Generator().manual_seed(0))
        fresh = not path.is_file()
        if fresh:
            export_onnx(self.module, probe, path)
        try:
            return self._checked(path, probe)
        except Exception:  # a truncated, corrupt or stale cache file: export again, once
            if fresh:
                raise
            export_onnx(self.module, probe, path)
            return self._checked(path, probe)

    def _checked(self, path: Path, probe: torch.Tensor) -> Run:
        """The runtime's network from `path`, once it reproduces PyTorch on `probe` (now or remembered)."""
        run = LOADERS[self.runtime](path, torch.get_num_threads())
        stamp = path.with_name(f"{path.name}.{self.runtime}.checked")
        key = self._check_key(path)
        if _read_text(stamp) == key:
            return run
        for want, have in zip(self._eager(probe), run(probe.numpy()), strict=True):
            tolerance = AGREEMENT * max(float(want.abs().max()), 1e-6)
            if have.shape != tuple(want.shape) or float(np.abs(have - want.numpy()).max()) > tolerance:
                raise VprdbError(f"{self.runtime} disagrees with PyTorch at input size {tuple(probe.shape)}")
        _write_atomically(stamp, key)
        return run

    def _check_key(self, path: Path) -> str:
        """What a remembered check holds for: this file, this runtime and this network code."""
        runtime = f"{self.runtime}=={runtime_version(self.runtime)}"
        return f"{file_digest(path)} {runtime} {code_fingerprint(self.module)}"

    def _fall_back(self, reason: str) -> None:
        warnings.warn(f"{self.name}: running eager PyTorch ({reason})", RuntimeWarning, stacklevel=3)
        self.runtime = "torch"
