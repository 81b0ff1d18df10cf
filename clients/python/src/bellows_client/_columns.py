"""A run's samples from columnar ReadRun batches into arrays named as the
CSV export's columns (docs/runs.md, "Export columns"), with their units.

Values that do not exist are NaN in float columns, None in text columns
and masked (numpy) or <NA> (pandas) in the optional truth columns; never 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ._proto.bellows.v1 import runs_pb2

if TYPE_CHECKING:
    import pandas as pd

# RunColumns fields read as one value a sample, and their export column names.
_SCALARS: list[tuple[str, str]] = [
    ("proximal_u_rad", "u_proximal_rad"),
    ("proximal_v_rad", "v_proximal_rad"),
    ("distal_u_rad", "u_distal_rad"),
    ("distal_v_rad", "v_distal_rad"),
    ("overall_u_rad", "u_overall_rad"),
    ("overall_v_rad", "v_overall_rad"),
]
# Fields of several values a sample: (field, values per sample, dtype).
_WIDE: dict[str, tuple[int, Any]] = {
    "raw": (4, np.uint32),
    "frequency_hz": (4, np.float64),
    "inductance_h": (4, np.float64),
    "quality": (4, np.uint32),
    "tip_position_m": (3, np.float64),
    "imu_quaternion": (4, np.float64),
    "imu_bend_rad": (2, np.float64),
    "pressures_pa": (4, np.float64),
    "pressures_ack_pa": (4, np.float64),
}
_ONE: dict[str, Any] = {
    "sequence": np.uint64,
    "acquired_time_us": np.int64,
    "t_s": np.float64,
    "status": np.uint32,
    "lateral_displacement_x_m": np.float64,
    "lateral_displacement_y_m": np.float64,
    "calibration": np.uint32,
    "valid": np.bool_,
    "held": np.int8,
    "outside_calibrated_range": np.int8,
    "setpoint_u_rad": np.float64,
    "setpoint_v_rad": np.float64,
    **{f: np.float64 for f, _ in _SCALARS},
}


class Accumulator:
    """Collects columnar ReadRun batches; ``arrays()`` or ``frame()`` joins
    them, once: each field's batches are freed as they are joined, so a read
    holds its data about once, not twice."""

    def __init__(self) -> None:
        self._parts: dict[str, list[npt.NDArray[Any]]] = {f: [] for f in [*_ONE, *_WIDE, "flags", "reasons"]}
        # Texts across batches: each batch indexes its own table, remapped here.
        self._texts: list[str] = [""]
        self._text_index: dict[str, int] = {"": 0}
        self.rows = 0

    def _remap(self, strings: Any) -> npt.NDArray[np.intp]:
        out = np.empty(len(strings), dtype=np.intp)
        for i, t in enumerate(strings):
            j = self._text_index.get(t)
            if j is None:
                j = self._text_index[t] = len(self._texts)
                self._texts.append(t)
            out[i] = j
        return out

    def add(self, c: runs_pb2.RunColumns) -> None:
        n = c.rows
        got: dict[str, npt.NDArray[Any]] = {}
        for f, dtype in _ONE.items():
            got[f] = np.array(getattr(c, f), dtype=dtype)
            if len(got[f]) != n:
                raise ValueError(f"RunColumns.{f} has {len(got[f])} values for {n} rows")
        for f, (width, dtype) in _WIDE.items():
            a = np.array(getattr(c, f), dtype=dtype)
            if f in ("raw", "quality") and len(a) == 0:
                # Read with omit_raw: the export writes 0 for both.
                a = np.zeros(n * width, dtype=dtype)
            if len(a) != n * width:
                raise ValueError(f"RunColumns.{f} has {len(a)} values for {n} rows of {width}")
            got[f] = a.reshape(n, width)
        flags = np.array(c.channel_flags, dtype=np.intp)
        reasons = np.array(c.invalid_reasons, dtype=np.intp)
        if len(flags) != 4 * n or len(reasons) != n:
            raise ValueError(f"RunColumns text indices do not match {n} rows")
        if n and max(flags.max(initial=0), reasons.max(initial=0)) >= len(c.strings):
            raise ValueError("RunColumns text index beyond its strings")
        remap = self._remap(c.strings)
        got["flags"] = remap[flags].reshape(n, 4)
        got["reasons"] = remap[reasons]
        # Kept only once the whole batch is known good: a malformed one changes nothing.
        for f, a in got.items():
            self._parts[f].append(a)
        self.rows += n

    def _joined(self, f: str) -> npt.NDArray[Any]:
        parts = self._parts.pop(f, [])
        if parts:
            return np.concatenate(parts)
        if f == "flags":
            return np.empty((0, 4), dtype=np.intp)
        width, dtype = _WIDE.get(f, (0, _ONE.get(f, np.intp)))
        return np.empty((0, width) if width else 0, dtype=dtype)

    def _columns(self, text: Any, truth: Any) -> dict[str, Any]:
        """Every column in the CSV export's order; ``text(codes, absent_empty)``
        makes a text column from indices into the texts, ``truth(codes)`` an
        optional truth column from -1/0/1."""
        if not self._parts:
            raise RuntimeError("the batches were joined already: arrays() or frame(), once")
        j = {f: self._joined(f) for f in list(self._parts)}
        self._parts = {}
        out: dict[str, Any] = {
            "sequence": j["sequence"],
            "time": j["acquired_time_us"].astype("datetime64[us]"),
            "t_s": j["t_s"],
            "status": np.minimum(j["status"], 0xFFFF).astype(np.uint16),
        }
        for c in range(4):
            out[f"ch{c}_raw"] = j["raw"][:, c]
            out[f"ch{c}_frequency_hz"] = j["frequency_hz"][:, c]
            out[f"ch{c}_inductance_h"] = j["inductance_h"][:, c]
            out[f"ch{c}_quality"] = np.minimum(j["quality"][:, c], 0xFFFF).astype(np.uint16)
            out[f"ch{c}_flags"] = text(j["flags"][:, c], False)
        for f, name in _SCALARS:
            out[name] = j[f]
        for i, axis in enumerate("xyz"):
            out[f"tip_{axis}_m"] = j["tip_position_m"][:, i]
        out["lateral_x_m"] = j["lateral_displacement_x_m"]
        out["lateral_y_m"] = j["lateral_displacement_y_m"]
        out["calibration_version"] = j["calibration"]
        out["valid"] = j["valid"]
        for f in ("held", "outside_calibrated_range"):
            out[f] = truth(j[f])
        out["invalid_reasons"] = text(j["reasons"], True)
        for i, q in enumerate(("qx", "qy", "qz", "qw")):
            out[f"imu_{q}"] = j["imu_quaternion"][:, i]
        out["u_imu_rad"] = j["imu_bend_rad"][:, 0]
        out["v_imu_rad"] = j["imu_bend_rad"][:, 1]
        out["u_setpoint_rad"] = j["setpoint_u_rad"]
        out["v_setpoint_rad"] = j["setpoint_v_rad"]
        for p in range(4):
            out[f"p{p + 1}_cmd_pa"] = j["pressures_pa"][:, p]
        for p in range(4):
            out[f"p{p + 1}_ack_pa"] = j["pressures_ack_pa"][:, p]
        return out

    def arrays(self) -> dict[str, npt.NDArray[Any]]:
        """Every column as a numpy array, in the CSV export's order. ``time``
        is datetime64[us] (UTC); text columns are object arrays (None where
        absent); ``held`` and ``outside_calibrated_range`` are masked
        boolean arrays, masked where unknown."""
        texts = np.array(self._texts, dtype=object)

        def text(codes: npt.NDArray[np.intp], absent_empty: bool) -> npt.NDArray[Any]:
            out = texts[codes]
            if absent_empty:
                out[codes == 0] = None
            return out

        def truth(codes: npt.NDArray[np.int8]) -> npt.NDArray[Any]:
            return np.ma.masked_array(codes == 1, mask=codes < 0)

        return self._columns(text, truth)

    def frame(self) -> pd.DataFrame:
        """The columns as a pandas DataFrame with the dtypes
        ``pandas.read_parquet`` gives the Parquet export: ``time`` as
        datetime64[us, UTC], text as pandas' string dtype (missing where
        absent), and the truths that may be unknown as ``bool`` when every
        one is known, else as objects holding None where one is not."""
        import pandas as pd

        texts = np.array(self._texts, dtype=object)
        # pyarrow gives an Arrow string column pandas' string dtype where
        # pandas infers strings (pandas 3 does), and objects where it does not.
        pandas_3 = int(pd.__version__.split(".", 1)[0]) >= 3
        infer_string = pandas_3 or bool(pd.get_option("future.infer_string"))
        string_dtype: Any = "str" if infer_string else object

        def text(codes: npt.NDArray[np.intp], absent_empty: bool) -> Any:
            values = texts[codes]
            if absent_empty:
                values[codes == 0] = None
            return pd.array(values, dtype=string_dtype) if infer_string else values

        def truth(codes: npt.NDArray[np.int8]) -> Any:
            if (codes >= 0).all():
                return codes == 1
            out = np.where(codes == 1, True, False).astype(object)
            out[codes < 0] = None
            return out

        cols = self._columns(text, truth)
        cols["time"] = pd.DatetimeIndex(cols["time"]).tz_localize("UTC")
        frame: pd.DataFrame = pd.DataFrame(cols, copy=False)
        return frame


def column_names() -> list[str]:
    """Every column, in the CSV export's order: those an empty read has."""
    return list(Accumulator().arrays())
