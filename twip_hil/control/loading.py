"""Controllers by SPEC: a built-in, an installed plug-in, a module or a file.

A SPEC is one of

- ``hinf`` or ``lqr``, the built-ins (also registered as entry points, so that a listing of
  the group shows them beside the plug-ins);
- a name of the entry-point group ``twip_hil.controllers``, which installed packages fill;
- ``package.module:ATTR``, imported from the Python path;
- ``path/to/file.py:ATTR``, loaded from that file.

``ATTR`` is called as ``ATTR(params, rate_hz, **options)`` and must return an object with a
``name`` and ``torque(theta, theta_dot, phi_dot, phi_dot_ref) -> float``. Whatever goes wrong
on the way (a missing file, a syntax error, a missing attribute, options the factory refuses,
an object without ``torque``) is a ``ControllerSpecError`` naming the SPEC: bad usage, found
before any port is opened. The ``ControllerSource`` of what was loaded (its import target, the
SHA-256 of its source file, a plug-in's distribution version) goes into the run's log, so that
``replay --verify`` can refuse to check a log against other code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.metadata
import sys
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import twip_hil
from twip_hil import files
from twip_hil.control.controller import Controller, HInfWeights
from twip_hil.control.model import TwipParams
from twip_hil.errors import UsageError

ENTRY_POINT_GROUP = "twip_hil.controllers"
SOURCE_LIMIT_BYTES = 16 << 20
BUILTINS = {
    "hinf": "twip_hil.control.controller:hinf",
    "lqr": "twip_hil.control.controller:lqr",
}
"""The built-ins' targets, the same as their entry points in pyproject.toml: resolved here
first, so that no installed package can shadow the paper's law under its name."""


class ControllerSpecError(UsageError):
    """A controller SPEC that cannot be loaded or built; the message names the SPEC."""


@dataclass(frozen=True)
class ControllerSource:
    """Where a controller came from, as recorded in the log."""

    spec: str
    target: str  # "module:ATTR", or "path/to/file.py:ATTR" for a file
    sha256: str | None  # of the source file that defines ATTR's module
    version: str | None = None  # the distribution's, for an entry point

    def to_dict(self) -> dict[str, str]:
        out = {"spec": self.spec, "target": self.target}
        if self.sha256 is not None:
            out["sha256"] = self.sha256
        if self.version is not None:
            out["version"] = self.version
        return out

    def changes_since(self, recorded: Mapping[str, Any]) -> str | None:
        """What differs from the source ``recorded`` in a log (None: nothing): the file's
        SHA-256, or the distribution's version. A built-in is twip-hil's own code, recorded
        by twip-hil's version."""
        for key, now in (("sha256", self.sha256), ("version", self.version)):
            then = recorded.get(key)
            if then is not None and then != now:
                shown = (then[:12], (now or "none")[:12]) if key == "sha256" else (then, now)
                return f"its {key} was {shown[0]} in the run, is {shown[1]} now"
        return None


def is_file_spec(spec: str) -> bool:
    path, sep, _ = spec.rpartition(":")
    return bool(sep) and (path.endswith(".py") or "/" in path)


def resolve(spec: str) -> tuple[Callable[..., Any], ControllerSource]:
    """The factory a SPEC names and where it came from."""
    spec = spec.strip()
    if not spec:
        raise ControllerSpecError("controller: empty SPEC")
    if spec in BUILTINS:
        factory, _ = _from_target(spec, BUILTINS[spec])
        return factory, ControllerSource(spec, BUILTINS[spec], None, twip_hil.__version__)
    if is_file_spec(spec):
        return _from_file(spec)
    if ":" in spec:
        return _from_target(spec, spec)
    return _from_entry_point(spec)


def build(
    spec: str,
    params: TwipParams,
    rate_hz: float,
    options: Mapping[str, Any] | None = None,
) -> tuple[Controller, ControllerSource]:
    """The controller a SPEC builds with ``options``, checked to have what the loop calls."""
    factory, source = resolve(spec)
    try:
        controller = factory(params, rate_hz, **dict(options or {}))
    except TypeError as exc:
        raise ControllerSpecError(f"controller {spec}: bad options: {exc}") from None
    except Exception as exc:  # the user's code: any failure is the SPEC's, said in one line
        raise ControllerSpecError(f"controller {spec}: {type(exc).__name__}: {exc}") from None
    return adapt(controller, spec), source


def options_for(
    spec: str, options: Mapping[str, Any], weights: HInfWeights | None
) -> dict[str, Any]:
    """The options ``build`` passes: for ``hinf``, the ``[weights]`` under ``options``."""
    if spec.strip() == "hinf" and weights is not None:
        return {**dataclasses.asdict(weights), **options}
    return dict(options)


def logged_spec(spec: str, recorded: Mapping[str, Any]) -> str:
    """The SPEC to load a logged controller by: a file by the absolute path it was loaded
    from (the run's working directory is not this one's)."""
    target = recorded.get("target")
    return target if is_file_spec(spec) and isinstance(target, str) else spec


def parse_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--controller-opt``, the value read as TOML (``kp=40``,
    ``gains=[1, 2]``, ``mode="fast"``); a bare word that is no TOML value is a string."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key.isidentifier():
        raise ControllerSpecError(f"--controller-opt {text!r}: expected KEY=VALUE")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError):
        if value.replace("_", "").replace("-", "").isalnum() and not value[0].isdigit():
            return key, value
        raise ControllerSpecError(
            f"--controller-opt {text!r}: {value} is not a TOML value (a number, true, a "
            '"string", [a, list])'
        ) from None


def adapt(controller: Any, spec: str) -> Controller:
    """``controller`` with an ``evaluate`` (from its ``torque`` where it has none) and a
    string ``name``, or a ControllerSpecError saying what it lacks."""
    if not callable(getattr(controller, "torque", None)):
        raise ControllerSpecError(
            f"controller {spec}: what it built ({type(controller).__name__}) has no torque() method"
        )
    name = getattr(controller, "name", None)
    if not isinstance(name, str) or not name:
        raise ControllerSpecError(f"controller {spec}: what it built has no name (a str)")
    if callable(getattr(controller, "evaluate", None)):
        return controller
    return _TorqueOnly(controller)


class _TorqueOnly:
    """A controller with ``torque`` alone, given the ``evaluate`` the loop calls."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name: str = inner.name
        self.params = getattr(inner, "params", None)

    def torque(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> float:
        return self.inner.torque(theta, theta_dot, phi_dot, phi_dot_ref)

    def evaluate(
        self, theta: float, theta_dot: float, phi_dot: float, phi_dot_ref: float = 0.0
    ) -> tuple[float, dict[str, float]]:
        return self.inner.torque(theta, theta_dot, phi_dot, phi_dot_ref), {}

    def reset(self) -> None:
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def __getattr__(self, name: str) -> Any:  # its other parts (a vectorized form, ...)
        return getattr(self.inner, name)


def source_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _attribute(module: ModuleType, attr: str, spec: str) -> Callable[..., Any]:
    factory: Any = module
    for part in attr.split("."):
        try:
            factory = getattr(factory, part)
        except AttributeError:
            raise ControllerSpecError(
                f"controller {spec}: {module.__name__} has no attribute {attr!r}"
            ) from None
    if not callable(factory):
        raise ControllerSpecError(f"controller {spec}: {attr} is not callable")
    return factory


def _module_sha256(module: ModuleType) -> str | None:
    file = getattr(module, "__file__", None)
    return source_sha256(Path(file)) if file and Path(file).is_file() else None


def _from_target(spec: str, target: str, version: str | None = None):
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ControllerSpecError(f"controller {spec}: expected package.module:ATTR")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or whatever the module raises while importing
        raise ControllerSpecError(
            f"controller {spec}: cannot import {module_name}: {type(exc).__name__}: {exc}"
        ) from None
    factory = _attribute(module, attr, spec)
    return factory, ControllerSource(spec, target, _module_sha256(module), version)


def _from_file(spec: str):
    file_text, _, attr = spec.rpartition(":")
    path = Path(file_text).expanduser()
    try:
        with files.open_regular(path) as fh:  # never a FIFO or a device
            source = fh.read(SOURCE_LIMIT_BYTES + 1)
    except (files.FileError, OSError) as exc:
        raise ControllerSpecError(f"controller {spec}: {exc}") from None
    if len(source) > SOURCE_LIMIT_BYTES:
        raise ControllerSpecError(f"controller {spec}: {file_text} is larger than 16 MiB")
    digest = hashlib.sha256(source).hexdigest()
    # One module per file and content: a changed file loads afresh, the same one is not
    # re-run. The bytes hashed are the bytes run: the file is not read a second time.
    where = str(path.resolve())
    key = hashlib.sha256(f"{where}\0{digest}".encode()).hexdigest()[:12]
    name = f"twip_hil_user.{path.stem}_{key}"
    module = sys.modules.get(name)
    if module is None:
        module = ModuleType(name)
        module.__file__ = where
        sys.modules[name] = module  # dataclasses and pickling look the module up by name
        try:
            exec(compile(source, str(path), "exec"), module.__dict__)
        except Exception as exc:
            del sys.modules[name]
            where = f" (line {exc.lineno})" if isinstance(exc, SyntaxError) else ""
            raise ControllerSpecError(
                f"controller {spec}: {type(exc).__name__}{where}: {exc}"
            ) from None
    factory = _attribute(module, attr, spec)
    return factory, ControllerSource(spec, f"{where}:{attr}", digest)


def _from_entry_point(spec: str):
    found = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP, name=spec)
    if not found:
        names = sorted({*BUILTINS, *controller_names()})
        raise ControllerSpecError(
            f"unknown controller {spec!r}: choose one of {', '.join(names)}, "
            "package.module:ATTR or path/to/file.py:ATTR"
        )
    entry = next(iter(found))
    version = entry.dist.version if entry.dist is not None else None
    return _from_target(spec, entry.value, version)


def controller_names() -> list[str]:
    """The names registered in the entry-point group, built-ins included."""
    return sorted({e.name for e in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)})
