"""The sample schema: what one IMU sample is, everywhere in the project.

A block of samples is a numpy structured array of ``SAMPLE_DTYPE``. Units are SI and
sit in the field names:

============== ======= ===================================================================
field          shape   meaning
============== ======= ===================================================================
t_s            ()      sample time, s. Device time (0x91 system time, unwrapped) when the
                       frame carries one, otherwise the host receive time.
host_t_s       ()      host monotonic receive time, s; NaN when decoded from a file
acc_mps2       (3,)    specific force in the sensor frame, m/s^2 (gravity included)
gyro_radps     (3,)    angular rate in the sensor frame, rad/s
mag_uT         (3,)    magnetic flux density in the sensor frame, uT
quat_wxyz      (4,)    onboard orientation, unit quaternion w, x, y, z (sensor -> navigation)
euler_rad      (3,)    onboard roll, pitch, yaw, rad
lin_acc_mps2   (3,)    gravity-removed acceleration (legacy packet 0xA5), m/s^2
pressure_pa    ()      air pressure, Pa
temperature_c  ()      sensor temperature, deg C
status         ()      0x91 status word (0 when absent)
user_id        ()      0x90 user id, -1 when absent
============== ======= ===================================================================

Floating fields a frame does not carry are NaN. Sensor values are float32, the precision
the CH110 sends; times are float64.

As a table (CSV, JSON lines), one column per component, named ``quantity_axis_unit``:
``t_s``, ``acc_x_mps2`` ... ``gyro_z_radps``, ``mag_x_uT``, ``quat_w`` ... ``quat_z``,
``euler_roll_rad``; the same names ``neurit-import --format generic`` reads.
"""
from __future__ import annotations

import numpy as np

SAMPLE_DTYPE = np.dtype(
    [
        ("t_s", "<f8"),
        ("host_t_s", "<f8"),
        ("acc_mps2", "<f4", (3,)),
        ("gyro_radps", "<f4", (3,)),
        ("mag_uT", "<f4", (3,)),
        ("quat_wxyz", "<f4", (4,)),
        ("euler_rad", "<f4", (3,)),
        ("lin_acc_mps2", "<f4", (3,)),
        ("pressure_pa", "<f4"),
        ("temperature_c", "<f4"),
        ("status", "<u2"),
        ("user_id", "<i2"),
    ]
)

STANDARD_GRAVITY_MPS2 = 9.80665
UT_PER_GAUSS = 100.0


def empty_samples(n: int) -> np.ndarray:
    """``n`` samples with every measurement absent (NaN), status 0 and user id -1."""
    return np.repeat(_ABSENT, n)


def _absent_sample() -> np.ndarray:
    sample = np.zeros(1, dtype=SAMPLE_DTYPE)
    for name in SAMPLE_DTYPE.names:
        if SAMPLE_DTYPE[name].base.kind == "f":
            sample[name] = np.nan
    sample["user_id"] = -1
    return sample


_ABSENT = _absent_sample()


def has_magnetometer(samples: np.ndarray) -> bool:
    """True when every sample carries a finite magnetometer reading."""
    return bool(len(samples)) and bool(np.isfinite(samples["mag_uT"]).all())


_AXES = {"quat_wxyz": "wxyz", "euler_rad": ("roll", "pitch", "yaw")}


def _split(field: str) -> tuple[str, str]:
    """``acc_mps2`` -> (``acc``, ``mps2``): the quantity and its unit."""
    quantity, _, unit = field.rpartition("_")
    return quantity, unit


def column_names() -> list[str]:
    """The flat table columns of ``SAMPLE_DTYPE``, in field order."""
    names = []
    for field in SAMPLE_DTYPE.names:
        shape = SAMPLE_DTYPE[field].shape
        if not shape:
            names.append(field)
        elif field == "quat_wxyz":
            names += [f"quat_{axis}" for axis in _AXES[field]]
        else:
            quantity, unit = _split(field)
            names += [f"{quantity}_{axis}_{unit}" for axis in _AXES.get(field, "xyz")]
    return names


def table_rows(samples: np.ndarray):
    """Rows of plain Python numbers, in ``column_names()`` order."""
    for sample in samples:
        row = []
        for field in SAMPLE_DTYPE.names:
            value = sample[field]
            row += [v.item() for v in value] if np.ndim(value) else [value.item()]
        yield row
