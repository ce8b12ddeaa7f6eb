"""Channel maps: which driver channel feeds which bellows.

A real pressure terminal has more channels than the arm has bellows (a Festo VTEM
has 16), wired in whatever order the tubing allowed. A :class:`ChannelMap` says,
for every model input (bellows ``i``, as the model numbers it), which driver
channel feeds it; the driver channels it does not name are *unused* and held
vented (0 Pa gauge) by the safety layer.

Numbering: the Python API is 0-based (``ChannelMap.channels[i]`` is the 0-based
driver channel of model input ``i``); everything people see -- the ``channel_map``
option, the ``[wiring]`` table of a parameter file, CLI output, log columns -- is
1-based, as the papers and the devices' manuals number bellows and valves. For
ExtenSA, bellows ``i`` (1-based) sits at ``2 pi i / N + angle_offset``
(:func:`softctl.models.extensa.bellows_angles`); six bellows: 1 at 60 deg, 2 at
120 deg, ..., 6 on +x.

Where a map comes from (:func:`resolve_map`):

* the reserved driver option ``channel_map`` (``--opt channel_map=3,4,1,2,6,5``:
  bellows 1 on driver channel 3, bellows 2 on 4, ...), taken out of the options by
  :func:`softctl.hardware.build_plant` before the driver is constructed, so a
  plug-in never sees it;
* the ``[wiring]`` table of a parameter file (``--params FILE.toml``)::

      [wiring]
      channel_map = [3, 4, 1, 2, 6, 5]     # driver channel (1-based) of bellows 1..N
      driver_channels = 8                  # optional: the driver's channel count, checked
      pressure_gain = [1, 1, -1, 1, 1, 1]  # optional: pressure-sensor gain per bellows

  (``softctl hw identify --out FILE.toml`` writes it);
* none: a driver with exactly as many channels as the model has inputs is wired
  1:1; a driver with more channels is an error that asks for a map (no silent
  "first N channels" default: a wrong guess pressurises the wrong bellows).

``pressure_gain``: a reading of the driver's pressure sensor on the channel of
bellows ``i`` is ``gain_i`` times the pressure in it (a sign-flipped or mis-scaled
sensor, as :mod:`softctl.hardware.identify` finds them); the plant divides it out,
so estimators see Pa. It changes nothing that is sent.

How the plant applies a map (:class:`~softctl.hardware.plant.HardwarePlant`): a
command ``u`` (model side, shape ``(N,)``) is expanded to the driver's channels
(:meth:`ChannelMap.expand`, unused channels 0 Pa) and goes through the
:class:`~softctl.hardware.safety.SafeController`, which stays per *driver* channel
(limits, slew, counts, vents); the unused channels' safety limits are narrowed to
``[0, 0]`` (:meth:`ChannelMap.safety_config`), so nothing can pressurise them.
Measured pressures are picked back (:meth:`ChannelMap.measured`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FileFormatError, InputError, ParameterError, ShapeError

#: the reserved driver option (``--opt channel_map=...``); never passed to a driver
OPTION = "channel_map"
#: the parameter-file table
TABLE = "wiring"
_TABLE_KEYS = ("channel_map", "driver_channels", "pressure_gain")


@dataclass(frozen=True)
class ChannelMap:
    """Model input -> driver channel (see the module docstring).

    Parameters
    ----------
    channels : 0-based driver channel of each model input, in model order (distinct)
    n_driver : number of driver channels
    pressure_gain : per model input, the gain of the pressure sensor on its channel
        (reading = gain x pressure); empty: all 1
    source : where the map came from, for messages (not compared)
    """

    channels: tuple
    n_driver: int
    pressure_gain: tuple = ()
    source: str = field(default="", compare=False)

    def __post_init__(self):
        where = f" ({self.source})" if self.source else ""
        if isinstance(self.n_driver, bool) or not isinstance(self.n_driver, (int, np.integer)) \
                or self.n_driver < 1:
            raise ParameterError(f"channel map{where}: the driver's channel count {self.n_driver!r} "
                                 "must be an integer >= 1")
        chans = tuple(self.channels)
        if not chans:
            raise ParameterError(f"channel map{where} is empty: it needs one driver channel per bellows")
        for i, c in enumerate(chans):
            if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < self.n_driver:
                shown = c + 1 if isinstance(c, (int, np.integer)) and not isinstance(c, bool) else c
                raise ParameterError(f"channel map{where}: bellows {i + 1} -> channel {shown!r} is not a "
                                     f"driver channel 1..{self.n_driver}")
        seen: dict[int, int] = {}
        for i, c in enumerate(chans):
            if int(c) in seen:
                raise ParameterError(f"channel map{where}: driver channel {int(c) + 1} is given to bellows "
                                     f"{seen[int(c)] + 1} and {i + 1}; each channel feeds one bellows")
            seen[int(c)] = i
        object.__setattr__(self, "channels", tuple(int(c) for c in chans))
        object.__setattr__(self, "n_driver", int(self.n_driver))
        gains = tuple(float(g) for g in self.pressure_gain)
        if gains and len(gains) != len(chans):
            raise ParameterError(f"channel map{where}: pressure_gain has {len(gains)} values for "
                                 f"{len(chans)} bellows")
        for i, g in enumerate(gains):
            if not (math.isfinite(g) and g != 0.0):
                raise ParameterError(f"channel map{where}: pressure_gain of bellows {i + 1} = {g!r} must be "
                                     "finite and non-zero")
        object.__setattr__(self, "pressure_gain", gains)

    # -- construction --------------------------------------------------------------------
    @classmethod
    def identity(cls, n: int, source: str = "one to one") -> "ChannelMap":
        """Model input ``i`` on driver channel ``i``, for a driver of ``n`` channels."""
        return cls(tuple(range(n)), n, source=source)

    @classmethod
    def from_labels(cls, labels, n_driver: int, pressure_gain=(), source: str = "") -> "ChannelMap":
        """From 1-based driver channels (a comma list ``"3,4,1"`` or a sequence of ints)."""
        return cls(parse_labels(labels, source or OPTION), n_driver, tuple(pressure_gain), source)

    # -- properties ------------------------------------------------------------------------
    @property
    def n_model(self) -> int:
        """Number of model inputs (bellows)."""
        return len(self.channels)

    @property
    def unused(self) -> tuple:
        """0-based driver channels that feed no bellows (held vented)."""
        used = set(self.channels)
        return tuple(c for c in range(self.n_driver) if c not in used)

    @property
    def gains(self) -> np.ndarray:
        """(n_model,) pressure-sensor gains (1 where none was given)."""
        return np.array(self.pressure_gain, float) if self.pressure_gain else np.ones(self.n_model)

    @property
    def is_identity(self) -> bool:
        """True for a 1:1 map over all driver channels with unit sensor gains."""
        return (self.n_driver == self.n_model and self.channels == tuple(range(self.n_model))
                and bool(np.all(self.gains == 1.0)))

    # -- applying it -------------------------------------------------------------------------
    def expand(self, u) -> np.ndarray:
        """Model-side pressures ``u`` (Pa, (n_model,)) -> driver channels (n_driver,), unused 0 Pa."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_model,):
            raise ShapeError(f"command refused: shape {u.shape} but the arm has {self.n_model} bellows "
                             f"(channel map {self.text()}), shape ({self.n_model},)")
        out = np.zeros(self.n_driver)
        out[list(self.channels)] = u
        return out

    def pick(self, p) -> np.ndarray:
        """Driver-channel values (n_driver,) -> model order (n_model,), as they are."""
        p = np.asarray(p, dtype=float)
        if p.shape != (self.n_driver,):
            raise ShapeError(f"driver values have shape {p.shape}; the driver has {self.n_driver} channels")
        return p[list(self.channels)]

    def measured(self, p) -> np.ndarray:
        """Driver pressure readings (Pa, (n_driver,)) -> model order, sensor gains divided out."""
        out = self.pick(p)
        if self.pressure_gain:
            out = out / self.gains
        return out

    def held_limits(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Driver limits (Pa, (n_driver,) each) with the unused channels narrowed to ``[0, 0]``.

        Raises :class:`ParameterError` when an unused channel cannot hold 0 Pa (its limits
        exclude it), naming the channel (1-based) and its limits.
        """
        lo = np.array(np.broadcast_to(np.asarray(lo, float), (self.n_driver,)))
        hi = np.array(np.broadcast_to(np.asarray(hi, float), (self.n_driver,)))
        for c in self.unused:
            if not lo[c] <= 0.0 <= hi[c]:
                raise ParameterError(f"channel map: unused driver channel {c + 1} must be held at 0 Pa, but its "
                                     f"limits are [{lo[c]:g}, {hi[c]:g}] Pa")
            lo[c] = hi[c] = 0.0
        return lo, hi

    def safety_config(self, config, driver_limits):
        """``config`` (a :class:`~softctl.hardware.safety.SafetyConfig` or None) with limits
        that hold the unused channels at 0 Pa (and keep any narrower limits it has)."""
        from .safety import SafetyConfig

        config = config if config is not None else SafetyConfig()
        lo, hi = self.held_limits(*driver_limits)
        if config.limits is not None:
            ulo = np.broadcast_to(np.asarray(config.limits[0], float), (self.n_driver,))
            uhi = np.broadcast_to(np.asarray(config.limits[1], float), (self.n_driver,))
            if config.only_narrow:
                from .safety import _check_narrows

                _check_narrows(ulo, uhi, *(np.broadcast_to(np.asarray(v, float), (self.n_driver,))
                                           for v in driver_limits), "driver")
            lo, hi = np.maximum(lo, ulo), np.minimum(hi, uhi)
        return dataclasses.replace(config, limits=(lo, hi))

    # -- describing it -----------------------------------------------------------------------
    def labels(self) -> list[int]:
        """1-based driver channel of each bellows."""
        return [c + 1 for c in self.channels]

    def text(self) -> str:
        """The ``channel_map`` option value, ``"3,4,1,2,6,5"`` (1-based)."""
        return ",".join(str(c) for c in self.labels())

    def describe(self) -> str:
        """One line for people: ``bellows 1..6 -> driver channels 3,4,1,2,6,5 of 8; 7, 8 held vented``."""
        n = self.n_model
        s = f"bellows 1..{n} -> driver channels {self.text()} of {self.n_driver}"
        if self.unused:
            s += f"; {', '.join(str(c + 1) for c in self.unused)} held vented"
        if self.pressure_gain and not np.all(self.gains == 1.0):
            s += "; pressure gains " + ",".join(f"{g:g}" for g in self.gains)
        if self.source:
            s += f" ({self.source})"
        return s

    def as_dict(self) -> dict:
        """JSON-ready, 1-based: ``{"channel_map", "driver_channels", "unused", "pressure_gain", "source"}``."""
        return {"channel_map": self.labels(), "driver_channels": self.n_driver,
                "unused": [c + 1 for c in self.unused], "pressure_gain": self.gains.tolist(),
                "source": self.source}

    def toml(self) -> str:
        """The ``[wiring]`` table that :func:`load_wiring` reads back."""
        lines = ["[wiring]",
                 f"channel_map = [{', '.join(str(c) for c in self.labels())}]   "
                 "# driver channel (1-based) of bellows 1..N",
                 f"driver_channels = {self.n_driver}"]
        if self.pressure_gain and not np.all(self.gains == 1.0):
            lines.append(f"pressure_gain = [{', '.join(repr(round(float(g), 4)) for g in self.gains)}]   "
                         "# reading / pressure, per bellows")
        return "\n".join(lines) + "\n"


def parse_labels(value, what: str = OPTION) -> tuple:
    """1-based driver channels (``"3,4,1"``, ``[3, 4, 1]``) -> 0-based tuple; errors name the item."""
    if isinstance(value, str):
        items = value.split(",")
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        items = list(np.atleast_1d(value))
    out = []
    for k, item in enumerate(items):
        s = item.strip() if isinstance(item, str) else item
        try:
            if isinstance(s, bool):
                raise ValueError
            f = float(s)
            if not f.is_integer():
                raise ValueError
            c = int(f)
        except (TypeError, ValueError):
            raise ParameterError(f"{what}: item {k + 1} ({item!r}) is not a channel number (1-based integer)") \
                from None
        if c < 1:
            raise ParameterError(f"{what}: item {k + 1} = {c}: driver channels are numbered from 1")
        out.append(c - 1)
    if not out:
        raise ParameterError(f"{what} is empty: give the driver channel (1-based) of each bellows")
    return tuple(out)


@dataclass(frozen=True)
class WiringTable:
    """The ``[wiring]`` table of a parameter file, before the driver is known.

    Attributes
    ----------
    channels : 0-based driver channel of each bellows
    driver_channels : the driver's channel count the file states (None: not stated)
    pressure_gain : per bellows (empty: all 1)
    source : ``"FILE [wiring]"``
    """

    channels: tuple
    driver_channels: int | None = None
    pressure_gain: tuple = ()
    source: str = ""

    def bind(self, n_driver: int) -> ChannelMap:
        """The :class:`ChannelMap` for a driver of ``n_driver`` channels (checked against the file)."""
        if self.driver_channels is not None and self.driver_channels != n_driver:
            raise ParameterError(f"{self.source}: driver_channels = {self.driver_channels}, but the driver has "
                                 f"{n_driver} channels (is it the right file for this controller?)")
        return ChannelMap(self.channels, n_driver, self.pressure_gain, self.source)


def load_wiring(path) -> WiringTable | None:
    """The ``[wiring]`` table of the parameter file ``path`` (None when it has none).

    Raises :class:`FileFormatError` naming the key for an unknown key or a malformed value.
    """
    from ..io import read_toml

    data = read_toml(path)
    if TABLE not in data:
        return None
    t = data[TABLE]
    src = f"{path} [{TABLE}]"
    if not isinstance(t, dict):
        raise FileFormatError(f"{path}: [{TABLE}] must be a table")
    bad = sorted(set(t) - set(_TABLE_KEYS))
    if bad:
        raise FileFormatError(f"{path}: unknown key [{TABLE}].{bad[0]}; allowed: {', '.join(_TABLE_KEYS)}")
    if "channel_map" not in t:
        raise FileFormatError(f"{path}: [{TABLE}] needs channel_map = [driver channel of bellows 1, 2, ...]")
    cm = t["channel_map"]
    if not isinstance(cm, list) or not all(isinstance(c, int) and not isinstance(c, bool) for c in cm):
        raise FileFormatError(f"{path}: [{TABLE}].channel_map = {cm!r} must be a list of integers (1-based)")
    try:
        chans = parse_labels(cm, f"{path}: [{TABLE}].channel_map")
    except ParameterError as e:
        raise FileFormatError(str(e)) from None
    nd = t.get("driver_channels")
    if nd is not None and (not isinstance(nd, int) or isinstance(nd, bool) or nd < len(chans)):
        raise FileFormatError(f"{path}: [{TABLE}].driver_channels = {nd!r} must be an integer >= "
                              f"{len(chans)} (the number of bellows mapped)")
    gains = t.get("pressure_gain", [])
    if not isinstance(gains, list) or not all(isinstance(g, (int, float)) and not isinstance(g, bool)
                                              for g in gains):
        raise FileFormatError(f"{path}: [{TABLE}].pressure_gain = {gains!r} must be a list of numbers")
    if gains and len(gains) != len(chans):
        raise FileFormatError(f"{path}: [{TABLE}].pressure_gain has {len(gains)} values; channel_map has "
                              f"{len(chans)}")
    if any(not math.isfinite(g) or g == 0 for g in gains):
        raise FileFormatError(f"{path}: [{TABLE}].pressure_gain = {gains!r}: every gain must be finite and "
                              "non-zero")
    if len(set(chans)) != len(chans):
        dup = next(c for c in chans if chans.count(c) > 1)
        raise FileFormatError(f"{path}: [{TABLE}].channel_map gives driver channel {dup + 1} to two bellows")
    return WiringTable(chans, nd, tuple(float(g) for g in gains), src)


def resolve_map(n_driver: int, option=None, table: "WiringTable | ChannelMap | None" = None,
                n_inputs: int | None = None, driver: str = "controller") -> ChannelMap:
    """The channel map of a plant (see the module docstring).

    Parameters
    ----------
    n_driver : the driver's channel count
    option : the ``channel_map`` option (1-based text or sequence) or None
    table : a parameter file's :class:`WiringTable`, a ready :class:`ChannelMap`, or None
    n_inputs : the model's input count when known (checked against the map)
    driver : its name, for messages

    Returns the map; identity when neither is given and the counts agree. Raises
    :class:`ParameterError` when both are given and differ, when the map's length is not
    ``n_inputs``, or when the driver has more channels than the model and no map says
    which to use.
    """
    maps = []
    if option is not None:
        maps.append(ChannelMap.from_labels(option, n_driver, source=f"--opt {OPTION}"))
    if table is not None:
        maps.append(table if isinstance(table, ChannelMap) else table.bind(n_driver))
        if maps[-1].n_driver != n_driver:
            raise ParameterError(f"channel map ({maps[-1].source}) is for {maps[-1].n_driver} driver channels; "
                                 f"{driver} has {n_driver}")
    if len(maps) == 2 and maps[0].channels != maps[1].channels:
        raise ParameterError(f"two channel maps disagree: --opt {OPTION}={maps[0].text()} and "
                             f"{maps[1].source} = {maps[1].text()}; give one")
    if maps:
        m = maps[-1] if len(maps) == 1 else dataclasses.replace(maps[0], pressure_gain=maps[1].pressure_gain)
        if n_inputs is not None and m.n_model != n_inputs:
            raise ParameterError(f"channel map ({m.source}) names {m.n_model} driver channels, but the model has "
                                 f"{n_inputs} inputs: give one driver channel per bellows, bellows 1 first")
        return m
    if n_inputs is not None and n_driver != n_inputs:
        if n_driver > n_inputs:
            raise ParameterError(
                f"{driver} has {n_driver} channels and the model {n_inputs} inputs: say which channel feeds "
                f"which bellows with --opt {OPTION}=C1,...,C{n_inputs} (1-based driver channels, bellows 1 "
                f"first) or a [{TABLE}] table in --params; `softctl hw identify` finds it")
        raise ParameterError(f"{driver} has {n_driver} channels, fewer than the model's {n_inputs} inputs")
    return ChannelMap.identity(n_driver)


def split_options(options) -> tuple[dict, object]:
    """``(driver options without channel_map, the channel_map value or None)``."""
    opts = dict(options or {})
    return opts, opts.pop(OPTION, None)


def labels_for(channels: Sequence[int]) -> str:
    """``[0, 3]`` -> ``"1, 4"``: 0-based channels as people read them."""
    return ", ".join(str(int(c) + 1) for c in channels)


def wiring_file_text(cmap: ChannelMap, comment: str = "", model: str | None = None) -> str:
    """A parameter file holding only ``cmap`` as its ``[wiring]`` table (``comment`` lines first)."""
    lines = [f"# {c}" if c else "#" for c in comment.splitlines()]
    if model:
        lines.append(f'model = "{model}"')
    if lines:
        lines.append("")
    return "\n".join(lines) + ("\n" if lines else "") + cmap.toml()


def replace_wiring_table(text: str, cmap: ChannelMap) -> str:
    """``text`` of a parameter file with its ``[wiring]`` table replaced by ``cmap`` (appended
    if it has none); every other line is kept as it was."""
    out, skipping = [], False
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("["):
            skipping = s.split("#", 1)[0].strip() == f"[{TABLE}]"
            if skipping:
                continue
        if not skipping:
            out.append(line)
    while out and not out[-1].strip():
        out.pop()
    return "\n".join(out) + ("\n\n" if out else "") + cmap.toml()


def check_output_path(out, inputs=(), force: bool = False) -> Path:
    """Where ``hw identify --out`` may write (see :func:`softctl.io.check_output_path`)."""
    from ..io import check_output_path as check

    return check(out, inputs, force, what="--out", exists_hint=f"use --force to replace its [{TABLE}] table")


__all__ = ["ChannelMap", "WiringTable", "OPTION", "TABLE", "load_wiring", "resolve_map", "parse_labels",
           "split_options", "labels_for", "wiring_file_text", "replace_wiring_table", "check_output_path"]
