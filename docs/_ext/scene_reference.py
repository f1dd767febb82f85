"""Generate the reference of scene and case keys from the readers in ``server/``.

The readers declare their keys imperatively, one :class:`parscale.server.config.Table`
call each (``number``, ``integer``, ``choice``, ``table``, ``raw``), with the default,
the bounds and the allowed values as arguments. This module records those calls while
:meth:`Scene.from_dict <parscale.server.scene.Scene.from_dict>` and
:meth:`Case.from_dict <parscale.server.case.Case.from_dict>` read a set of example
scenes that, together, take every branch of the readers. So the key names, types,
defaults, bounds and choices come from the code itself.

Units and one-line notes are not part of those declarations. They are taken from the
field table (``protocol/fields.py``) for boundary fields, and otherwise from the
comments of the annotated TOML examples in the docstrings of ``server/scene.py`` and
``server/case.py`` (``density = 1000.0   # kg/m^3``). A key without such a comment gets
an empty unit.

Two checks keep the generated page complete: every string literal a reader passes to a
``Table`` method anywhere in ``server/`` must appear in the trace, and every example
scene must validate. Either failure is a Sphinx warning (an error under ``-W``).

Run ``python docs/_ext/scene_reference.py`` to print the generated Markdown.
"""

from __future__ import annotations

import ast
import contextlib
import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]

# Placeholders stand for names a scene chooses; they appear literally in the key paths.
GAS, SOLID, LIQUID, VAPOUR, PHASE = "<gas>", "<solid>", "<liquid>", "<vapour>", "<phase>"

_GRID = {"nodes": 20}
_MATERIAL = {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0, "emissivity": 0.5}
_FLUX = {
    "kind": "flux",
    "T_fluid": 300.0,
    "h_fluid": 100.0,
    "Q_contact": 0.0,
    "Q_imposed": 0.0,
    "T_radiation": 300.0,
    "q_source": 0.0,
}


def _gas(**extra: Any) -> dict[str, Any]:
    spec = {
        "phase": "gas",
        "diffusivity": 2e-4,
        "molar_mass": 28.0,
        "initial": 0.0,
        "enthalpy": 0.0,
        "core_radius": 1.0,
        "surface": "flux",
        "c_fluid": 1e-3,
        "k_mass": 10.0,
        "N_imposed": 0.0,
        "c_wall": 0.0,
    }
    spec.update(extra)
    return spec


#: Scenes that together take every branch of the scene readers.
SCENES: list[dict[str, Any]] = [
    {  # constant properties, flux surface with radiation, every solver key
        "grid": _GRID,
        "material": _MATERIAL,
        "boundary": _FLUX,
        "solver": {
            "integrator": "auto",
            "rtol": 1e-6,
            "atol": 1e-6,
            "max_steps": 10000,
            "accuracy": 0.1,
        },
    },
    {  # property laws of temperature, Dirichlet surface
        "grid": _GRID,
        "material": {
            "density": 1000.0,
            "emissivity": 0.0,
            "conductivity": {"polynomial": [1.0, 1e-3]},
            "heat_capacity": {"T": [300.0, 900.0], "value": [300.0, 400.0]},
        },
        "boundary": {"kind": "dirichlet", "T_wall": 300.0, "q_source": 0.0},
        "solver": {"integrator": "cvode"},
    },
    {  # the same laws the other way round
        "grid": _GRID,
        "material": {
            "density": 1000.0,
            "heat_capacity": {"polynomial": [300.0, 0.1]},
            "conductivity": {"T": [300.0, 900.0], "value": [1.0, 2.0]},
        },
        "boundary": {"kind": "flux"},
    },
    {  # a mixture of phases
        "grid": _GRID,
        "material": {
            "emissivity": 0.0,
            "phases": {
                PHASE: {
                    "fraction": 1.0,
                    "density": 1000.0,
                    "heat_capacity": 300.0,
                    "conductivity": 1.0,
                }
            },
        },
    },
    {  # porous, non-isothermal: every species phase, reactions, evaporation
        "grid": _GRID,
        "material": {**_MATERIAL, "reference_temperature": 298.15},
        "pores": {"porosity": 0.5, "tortuosity": 1.0, "pore_radius": 5e-8},
        "species": {
            GAS: _gas(diffusivity_exponent=1.75, diffusivity_T_ref=300.0),
            VAPOUR: _gas(),
            SOLID: {
                "phase": "solid",
                "initial": 10.0,
                "enthalpy": 0.0,
                "core_radius": 1.0,
                "heat_capacity": 1e4,
                "conductivity": 0.3,
            },
            LIQUID: {
                "phase": "liquid",
                "molar_mass": 18.0,
                "density": 998.0,
                "initial": 1.0,
                "enthalpy": 0.0,
                "core_radius": 0.5,
                "heat_capacity": 7.5e4,
                "conductivity": 0.6,
            },
        },
        "reactions": [
            {
                "name": "r1",
                "stoichiometry": {GAS: -1.0, SOLID: -1.0},
                "orders": {GAS: 1.0},
                "A": 1.0,
                "beta": 0.0,
                "E": 1e7,
                "reversible": True,
                "reverse_A": 1.0,
                "reverse_beta": 0.0,
                "reverse_E": 0.0,
                "reverse_orders": {VAPOUR: 1.0},
                "enthalpy": 0.0,
                "c_minimum": 1e-3,
                "grain_model": "randomPore",
                "grain_solid": SOLID,
                "psi0": 1.0,
            },
            {
                "stoichiometry": {GAS: -1.0, SOLID: -1.0},
                "A": 1.0,
                "grain_model": "powerLaw",
                "alpha": 0.5,
            },
        ],
        "evaporation": [
            {
                "name": "e1",
                "liquid": LIQUID,
                "vapour": VAPOUR,
                "antoine": [8.07131, 1730.63, -39.724],
                "k": 1e5,
                "latent_heat": 4.07e7,
                "c_minimum": 1e-6,
            },
        ],
        "solver": {
            "integrator": "auto",
            "atol_concentration": 1e-10,
            "accuracy": 0.1,
            "accuracy_concentration": 1e-4,
        },
    },
    {  # porous, isothermal, a gas held at the surface
        "grid": _GRID,
        "pores": {"porosity": 0.4},
        "species": {GAS: _gas(surface="dirichlet"), SOLID: {"phase": "solid", "initial": 10.0}},
        "reactions": [{"stoichiometry": {GAS: -1.0, SOLID: -1.0}, "A": 1.0}],
        "solver": {"integrator": "rosenbrock"},
    },
    {  # shrinking core with a heat equation, Arrhenius rate, products
        "grid": _GRID,
        "material": _MATERIAL,
        "boundary": _FLUX,
        "shrinking_core": {
            "gas": GAS,
            "solid": SOLID,
            "size": "unchanging",
            "b": 1.0,
            "rho_B": 20.0,
            "D_e": 3e-6,
            "A": 0.3,
            "beta": 0.0,
            "E": 0.0,
            "enthalpy": -3.9e8,
            "products": {"<product>": 1.0},
            "c_fluid": 0.01,
            "k_mass": 0.5,
        },
    },
    {  # isothermal shrinking particle with a constant rate
        "grid": _GRID,
        "shrinking_core": {"gas": GAS, "size": "shrinking", "rho_B": 20.0, "k_s": 0.3},
    },
]


# The porous scene again with other species enthalpies: a default computed from them
# differs between the two, so the table says "computed" instead of one value.
SCENES.append(copy.deepcopy(SCENES[4]))
SCENES[-1]["species"][LIQUID]["enthalpy"] = -4e7
SCENES[-1]["species"][SOLID]["enthalpy"] = 1e6


def _case(
    scene: dict[str, Any], particles: dict[str, Any], time: dict[str, Any], boundary: dict[str, Any]
) -> dict[str, Any]:
    return {"scene": scene, "particles": particles, "time": time, "boundary": boundary}


#: Cases that together take every branch of the case reader.
CASES: list[dict[str, Any]] = [
    _case(
        SCENES[0],
        {"count": 2, "radius": 5e-3, "T_initial": 800.0},
        {"end": 1.0, "dt": 1e-3, "output_every": 0.5},
        {"T_fluid": 300.0, "h_fluid": {"t": [0.0, 1.0], "value": [100.0, 50.0]}},
    ),
    {
        **_case(
            SCENES[0],
            {"ids": [3, 7], "radius": [1e-3, 2e-3], "T_initial": [800.0, 700.0]},
            {"end": 2.0, "dt": 1e-3, "output": [0.5]},
            {},
        ),
        "output": {"format": "npz", "profiles": [3], "profile_every": 2},
    },
    _case(
        SCENES[0], {"count": 1, "radius": 5e-3, "T_initial": 800.0}, {"end": 2.0, "dt": 1e-3}, {}
    ),
]


@dataclass
class Key:
    """One declared key, merged over every traced read."""

    path: str
    kind: str = "raw"
    default: Any = ...
    minimum: float | None = None
    exclusive: bool = False
    maximum: float | None = None
    options: tuple[str, ...] = ()
    guarded: bool = False  # a ``has()`` on the same key came first
    sometimes_absent: bool = False  # a table it belongs to was read without it
    computed: bool = False  # its default differed between reads
    seen: set[str] = field(default_factory=set)  # TOML types of the values read


def _toml_type(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, dict):
        return "table"
    if isinstance(value, list):
        return "array of tables" if value and all(isinstance(v, dict) for v in value) else "array"
    return type(value).__name__


_RANK = {"raw": 0, "table": 1, "number": 2, "integer": 2, "choice": 2}
#: Placeholder names that stand for the same kind of table.
_SAME = {VAPOUR: GAS}


class _Recorder:
    """Patch :class:`Table` so that each declaration is recorded while readers run."""

    def __init__(self) -> None:
        self.keys: dict[str, Key] = {}
        self.instances: dict[int, tuple[str, set[str], Any]] = {}  # id -> path, read, table
        self._depth = 0
        self._asked: set[str] = set()

    @staticmethod
    def normalise(path: str) -> str:
        path = re.sub(r"\[\d+\]", "[]", path)
        for name, same in _SAME.items():
            path = path.replace(name, same)
        return path

    def record(self, table: Any, name: str, kind: str, **info: Any) -> None:
        path = self.normalise(table.key(name))
        key = self.keys.setdefault(path, Key(path))
        entry = self.instances.setdefault(id(table), (self.normalise(table._path), set(), table))
        entry[1].add(path)
        if "default" in info and isinstance(info["default"], str):
            index = re.findall(r"\[(\d+)\]", table._path)
            if index and info["default"].endswith(index[-1]):
                info["default"] = info["default"][: -len(index[-1])] + "<index>"
        if _RANK[kind] >= _RANK[key.kind]:
            if (
                _RANK[kind] == _RANK[key.kind]
                and "default" in info
                and key.default is not ...
                and info["default"] != key.default
            ):
                key.computed = True
            key.kind = kind
            for attr, value in info.items():
                setattr(key, attr, value)
        if path in self._asked:
            key.guarded = True

    @contextlib.contextmanager
    def patched(self):
        from parscale.server import config

        table = config.Table
        originals = {
            n: getattr(table, n) for n in ("raw", "number", "integer", "choice", "table", "has")
        }
        recorder = self

        def wrap(kind):
            original = originals[kind]

            def method(self, name, *args, **kwargs):
                outer = recorder._depth == 0
                recorder._depth += 1
                value = None
                try:
                    value = original(self, name, *args, **kwargs)
                    return value
                finally:
                    recorder._depth -= 1
                    if outer and kwargs.get("declared", True):
                        if kind == "raw" and name in self._data:
                            info_type = _toml_type(self._data[name])
                            recorder.keys.setdefault(
                                recorder.normalise(self.key(name)),
                                Key(recorder.normalise(self.key(name))),
                            ).seen.add(info_type)
                        if kind == "choice":
                            info = {
                                "options": tuple(args[0] if args else kwargs["options"]),
                                "default": args[1] if len(args) > 1 else kwargs.get("default", ...),
                            }
                        else:
                            info = {"default": args[0] if args else kwargs.get("default", ...)}
                        if kind in ("number", "integer"):
                            info.update(
                                minimum=kwargs.get("minimum"),
                                maximum=kwargs.get("maximum"),
                                exclusive=kwargs.get("exclusive", False),
                            )
                        recorder.record(self, name, kind, **info)

            return method

        def has(self, name):
            recorder._asked.add(recorder.normalise(self.key(name)))
            recorder.instances.setdefault(id(self), (recorder.normalise(self._path), set(), self))
            return originals["has"](self, name)

        try:
            for kind in ("raw", "number", "integer", "choice", "table"):
                setattr(table, kind, wrap(kind))
            table.has = has
            yield
        finally:
            for name, original in originals.items():
                setattr(table, name, original)

    def trace(self, reader, data: dict[str, Any]) -> None:
        self._asked = set()
        with self.patched():
            reader(copy.deepcopy(data))

    def finish(self) -> None:
        for key in self.keys.values():
            parent = key.path.rpartition(".")[0]
            for path, read, _ in self.instances.values():
                if path == parent and key.path not in read:
                    key.sometimes_absent = True


def trace_scene_keys() -> tuple[dict[str, Key], list[str]]:
    """Trace the scene and case readers; return the keys and any problems found."""
    from parscale.server.case import Case
    from parscale.server.scene import Scene

    problems = []
    scenes, cases = _Recorder(), _Recorder()
    for n, data in enumerate(SCENES):
        try:
            scenes.trace(Scene.from_dict, data)
        except Exception as exc:  # noqa: BLE001 - reported as a build warning
            problems.append(f"example scene {n} no longer validates: {exc}")
    for n, data in enumerate(CASES):
        try:
            cases.trace(Case.from_dict, data)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"example case {n} no longer validates: {exc}")
    scenes.finish()
    cases.finish()
    keys = dict(scenes.keys)
    for path, key in cases.keys.items():
        if path.startswith("scene."):
            continue
        parts = path.split(".")
        if parts[0] == "boundary" and len(parts) > 1:  # any boundary field of the scene
            parts[1] = "<field>"
            key.path = ".".join(parts)
        keys.setdefault("case:" + key.path, key)
    problems += _untraced_literals({k.rpartition(".")[2].split(":")[-1] for k in keys})
    return keys, problems


def _untraced_literals(traced: set[str]) -> list[str]:
    """String keys ``server/`` passes to a Table method that no trace declared."""
    found = []
    for path in sorted((ROOT / "server").rglob("*.py")):
        if path.name == "config.py":
            continue
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("number", "integer", "choice", "raw", "table")
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
            ):
                name = node.args[0].value
                if name not in traced:
                    found.append(
                        f"{path.relative_to(ROOT)}:{node.lineno}: key {name!r} is "
                        "read but not covered by docs/_ext/scene_reference.py "
                        "(add it to SCENES or CASES)"
                    )
    return found


# --- units and notes from the annotated examples -----------------------------------------

_UNIT_ATOMS = {"K", "m", "s", "kg", "kmol", "mol", "J", "W", "Pa", "1"}
_PLACEHOLDER_OF_PHASE = {"gas": GAS, "solid": SOLID, "liquid": LIQUID}


def _example_blocks(doc: str) -> list[list[str]]:
    """The literal blocks (after ``::``) of a reST docstring."""
    blocks, lines, current, indent = [], doc.splitlines(), None, 0
    for line in lines:
        if current is not None:
            if line.strip() and not line.startswith(" " * indent):
                blocks.append(current)
                current = None
            else:
                current.append(line[indent:])
                continue
        if line.rstrip().endswith("::"):
            current, indent = [], 4
    if current is not None:
        blocks.append(current)
    return blocks


def annotations(doc: str, prefix: str = "") -> dict[str, str]:
    """Map dotted keys to the comments of a docstring's annotated TOML examples."""
    notes: dict[str, str] = {}
    for block in _example_blocks(doc):
        sections: list[tuple[str, list[tuple[str, str]]]] = []
        header, entries, last = "", [], None
        for raw in block:
            line = raw.rstrip()
            stripped = line.strip()
            if not stripped:
                continue
            match = re.match(r"^\[\[?([^\]]+)\]\]?\s*(#.*)?$", stripped)
            if match:
                sections.append((header, entries))
                array = stripped.startswith("[[")
                header, entries, last = match[1] + ("[]" if array else ""), [], None
                continue
            if stripped.startswith("#") and last is not None:
                entries[last] = (
                    entries[last][0],
                    entries[last][1] + " " + stripped.lstrip("#").strip(),
                )
                continue
            match = re.match(r"^([A-Za-z_][\w]*)\s*=\s*(.*?)(?:\s+#\s*(.*))?$", stripped)
            if match:
                entries.append((match[1], (match[3] or "").strip()))
                last = len(entries) - 1
                if match[1] == "phase":
                    entries.append(("__phase__", match[2].strip().strip('"')))
        sections.append((header, entries))
        for header, entries in sections:
            phase = dict(entries).get("__phase__")
            head = header
            if phase and head.startswith("species."):
                head = "species." + _PLACEHOLDER_OF_PHASE.get(phase, head[8:])
            for name, note in entries:
                if name == "__phase__" or not note:
                    continue
                path = ".".join(p for p in (prefix, head, name) if p)
                notes.setdefault(path, note)
    return notes


def split_unit(note: str) -> tuple[str, str]:
    """Split a leading SI unit off a comment: ``"K, optional: ..."`` -> ``("K", ...)``.

    The unit must be followed by the end, a comma, colon or semicolon, "of ..." or a
    parenthesis; otherwise (``"kmol B per kmol A"``) the comment stays whole.
    """
    tokens = note.split(" ")
    unit, used = tokens[0], 1
    while unit.count("(") > unit.count(")") and used < len(tokens):
        unit += " " + tokens[used]
        used += 1
    bare = unit.rstrip(",:;")
    atoms = re.findall(r"[A-Za-z]+|\b1\b", bare)
    if (
        not atoms
        or any(a not in _UNIT_ATOMS for a in atoms)
        or not re.fullmatch(r"[A-Za-z0-9^/()* -]+", bare)
    ):
        return "", note
    rest = " ".join(tokens[used:])
    if rest and bare == unit and not rest.startswith(("of ", "(")):
        return "", note
    return bare, rest.lstrip(",:; ")


#: Notes for the names a scene chooses (they are not keys of the code).
PLACEHOLDERS = {
    GAS: "a gas species: any name, one table each",
    SOLID: "a solid species: any name, one table each",
    LIQUID: "a liquid species: any name, one table each",
    PHASE: "a phase of the mixture: any name, one table each",
    "<product>": "a gas product: its name and kmol per kmol of the reacting gas",
    "<field>": "a boundary field the scene accepts: a constant, one value per particle, "
    "or a table { t = [...], value = [...] } in time",
}


# --- rendering ---------------------------------------------------------------------------


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def _default(key: Key) -> str:
    if key.kind == "table":
        return "optional" if key.default is not ... or key.guarded else "required"
    if key.computed:
        return "computed"
    if key.default is ...:
        if key.guarded or key.sometimes_absent:
            return "conditional"
        return "required"
    if key.default is None:
        return "unset"
    return f"`{_fmt(key.default)}`"


def _allowed(key: Key) -> str:
    if key.options:
        return ", ".join(f"`{_fmt(o)}`" for o in key.options)
    parts = []
    if key.minimum is not None:
        parts.append(f"{'>' if key.exclusive else '≥'} {_fmt(key.minimum)}")
    if key.maximum is not None:
        parts.append(f"≤ {_fmt(key.maximum)}")
    return ", ".join(parts)


_TYPES = {
    "number": "number",
    "integer": "integer",
    "choice": "string",
    "table": "table",
    "raw": "value",
}
#: Tables whose keys that are boundary fields take their unit and meaning from the field table.
_BOUNDARY_TABLES = ("boundary", f"species.{GAS}", "shrinking_core")


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _title(parent: str) -> str:
    shown = parent.removeprefix("case:")
    if not shown:
        return "Top level"
    head, array, tail = shown.partition("[]")
    if not array:
        return f"`[{shown}]`"
    if not tail:
        return f"`[[{head}]]`"
    return f"`{tail.strip('.')}` in `[[{head}]]`"


def render(which: str = "scene") -> tuple[str, list[str]]:
    """Markdown tables of the scene (``which="scene"``) or case keys, and problems."""
    from parscale.protocol.fields import BOUNDARY_FIELDS
    from parscale.server import case, scene

    keys, problems = trace_scene_keys()
    notes = annotations(scene.__doc__ or "")
    notes.update({"case:" + k: v for k, v in annotations(case.__doc__ or "").items()})
    selected = [k for k in keys if k.startswith("case:") == (which == "case")]
    groups: dict[str, list[str]] = {}
    parents = {p.rpartition(".")[0] for p in keys}
    for path in selected:
        groups.setdefault(path.rpartition(".")[0] if "." in path else "", []).append(path)
    out = []
    for parent, paths in groups.items():
        out += [
            f"### {_title(parent)}",
            "",
            "| key | type | default | allowed | unit | notes |",
            "|---|---|---|---|---|---|",
        ]
        bare_parent = parent.removeprefix("case:")
        for path in paths:
            key = keys[path]
            name = path.rpartition(".")[2].removeprefix("case:")
            unit, note = split_unit(notes[path]) if path in notes else ("", "")
            kind = _TYPES[key.kind]
            if key.kind == "raw" and key.seen:
                kind = " or ".join(sorted(key.seen - {"table"}) + sorted(key.seen & {"table"}))
            default = _default(key)
            if path + "[]" in parents:
                kind, default = "array of tables", "`[]`" if key.default == [] else default
            elif path in parents and "table" not in kind:
                kind += " or table"
            if name in BOUNDARY_FIELDS and bare_parent in _BOUNDARY_TABLES:
                spec = BOUNDARY_FIELDS[name]
                unit, note = spec.unit, f"default of `{name}`: {spec.doc}"
            if name in PLACEHOLDERS:
                default = ""
                note = (
                    PLACEHOLDERS[name]
                    if bare_parent in ("species", "material.phases")
                    or name in ("<product>", "<field>")
                    else "a declared species' name"
                )
            out.append(
                "| "
                + " | ".join(
                    _cell(c) for c in (f"`{name}`", kind, default, _allowed(key), unit, note)
                )
                + " |"
            )
        out.append("")
    return "\n".join(out), problems


def setup(app):
    """Register the generator with the ``generated`` blocks of :mod:`generated_blocks`."""
    import generated_blocks

    generated_blocks.register("scene-keys", lambda: render("scene"))
    generated_blocks.register("case-keys", lambda: render("case"))
    app.setup_extension("generated_blocks")
    return {"parallel_read_safe": True, "parallel_write_safe": True}


if __name__ == "__main__":
    for which in ("scene", "case"):
        text, found = render(which)
        print(text)
        for problem in found:
            print("PROBLEM:", problem)
