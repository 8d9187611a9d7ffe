"""Pipeline parameters: defaults from luigi.cfg's [pipeline] section, values checked on arrival.

Every parameter that a user can get wrong is checked when a task is created, from the command
line, luigi.cfg or Python alike, so a bad value stops the run before any stage starts, with a
message that names the parameter, says what is wrong and gives a valid example.

Where defaults live (each in one place): the parameters that many stages share are in the
project's luigi.cfg `[pipeline]` section and nowhere else; every other parameter's default is in
the code that declares it (a settings dataclass where there is one). The project's luigi.cfg is
loaded first wherever the command runs (a cron job's folder is not the project's), and a
./luigi.cfg or LUIGI_CONFIG_PATH there overrides it.
"""
from __future__ import annotations

import json
from pathlib import Path

import luigi
from luigi.configuration.cfg_parser import LuigiConfigParser
from luigi.parameter import _no_value

from data.classes import CLASS_NAMES
from data.io import InputError


class ParameterError(InputError):
    """A parameter's value is unusable; the message names it and gives a valid example."""


def _checked_class(param_cls):
    class Checked(param_cls):
        def __init__(self, *args, name: str, check=None, example: str = "", **kwargs):
            self.config_name, self.flag = name, name.replace("_", "-")
            self.check, self.example = check, example
            super().__init__(*args, **kwargs)

        def _fail(self, value, why: str):
            example = f" (e.g. --{self.flag} {self.example})" if self.example else ""
            shown = f"'{json.dumps(list(value))}'" if isinstance(value, (list, tuple)) else repr(value)
            return ParameterError(f"--{self.flag} {shown}: {why}{example}")

        def parse(self, x):
            try:
                return super().parse(x)
            except ParameterError:
                raise
            except (ValueError, TypeError, KeyError) as err:
                raise self._fail(x, f"cannot be read ({err.__class__.__name__}: {err})") from None

        def normalize(self, x):
            try:
                value = super().normalize(x)
            except ParameterError:
                raise
            except (ValueError, TypeError) as err:
                raise self._fail(x, f"cannot be read ({err})") from None
            problem = self.check(value) if self.check else None
            if problem:
                raise self._fail(value, problem)
            return value

        def _value_iterator(self, task_name, param_name):
            """Luigi's order (command line, the task's own luigi.cfg section), then luigi.cfg's
            [pipeline] section, which sets a parameter for every task that takes it, then the code's
            default. A bad value in luigi.cfg names the file's section, when the task is created."""
            *given, default = super()._value_iterator(task_name, param_name)
            yield from given
            yield self._pipeline_value(self.config_name), None
            yield default

        def _pipeline_value(self, name: str):
            raw = luigi.configuration.get_config().get("pipeline", name, None)
            if raw is None:
                return _no_value
            try:
                return self.normalize(self.parse(raw))
            except ParameterError as err:
                why = str(err).split(": ", 1)[1]
                raise ParameterError(f"luigi.cfg [pipeline] {name} = {raw}: {why}") from None

    Checked.__name__ = Checked.__qualname__ = f"Checked{param_cls.__name__}"
    return Checked


PROJECT_CONFIG = Path(__file__).resolve().parents[1] / "luigi.cfg"


def load_project_config() -> None:
    """The project's luigi.cfg as the lowest layer of Luigi's configuration."""
    path = str(PROJECT_CONFIG)
    if path not in LuigiConfigParser._config_paths:
        LuigiConfigParser._config_paths.insert(0, path)
        LuigiConfigParser.reload()


load_project_config()
_CHECKED = {}
NO_DEFAULT = _no_value


def checked(param_cls, name: str, default, check=None, example: str = "", **kwargs):
    """A parameter whose values `check(value) -> problem or None` vets. luigi.cfg's [pipeline]
    section, or the task's own section, may set it; `default` (NO_DEFAULT: none) comes last."""
    cls = _CHECKED.setdefault(param_cls, _checked_class(param_cls))
    if default is not NO_DEFAULT:
        kwargs["default"] = default
    return cls(name=name, check=check, example=example, **kwargs)


def shared_parameter(param_cls, name: str, **kwargs) -> luigi.Parameter:
    """A parameter that many stages share: its default is luigi.cfg's [pipeline] value, the one
    place it is written (the code holds none)."""
    return checked(param_cls, name, NO_DEFAULT, **kwargs)


def unknown_pipeline_keys(task_classes) -> list[str]:
    """The keys of luigi.cfg's [pipeline] section that no task takes (a typo is otherwise silent)."""
    config = luigi.configuration.get_config()
    if not config.has_section("pipeline"):
        return []
    known = {name for cls in task_classes for name, _ in cls.get_params()}
    return sorted(set(config.options("pipeline")) - known)


def at_least(low):
    return lambda v: None if v >= low else f"must be at least {low}"


def between(low, high, why: str = ""):
    return lambda v: None if low <= v <= high else f"must lie in {low}..{high}{why}"


def positive(v):
    return None if v > 0 else "must be positive"


def fraction(v):
    return None if 0 < v <= 1 else "must lie in (0, 1]"


def known_classes(names):
    if not all(isinstance(n, str) for n in names):
        return "must be a JSON list of class names"
    unknown = [n for n in names if n not in CLASS_NAMES[1:]]
    return f"unknown class {unknown[0]!r}; known: {', '.join(CLASS_NAMES[1:])}" if unknown else None


def semantic_parameter() -> luigi.BoolParameter:
    """`--semantic false` runs the no-semantics baseline: no label constraint, no masks."""
    return shared_parameter(luigi.BoolParameter, "semantic", parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                            example="false",
                            description="false: the no-semantics baseline (no label constraint, no masks)")


def output_folder(path) -> str | None:
    """--output must be a folder or not exist yet (it is made): a file there cannot hold results."""
    return "is a file, not a folder: pass the folder that holds (or will hold) the results" \
        if Path(path).expanduser().is_file() else None


def output_parameter() -> luigi.Parameter:
    return shared_parameter(luigi.Parameter, "output", check=output_folder, description="output folder")
