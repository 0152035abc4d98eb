"""Parameters of the nonlinear single-track vehicle plant (SI units, units in the names).

Sources: the seed report's table 3.2 (mass, yaw inertia, cornering stiffnesses, axle distances) and
table 4.3 (steering limit). Every other value is a documented default for a 3 t vehicle; see
docs/vehicle_model.md for why each was chosen.

Conventions: stiffnesses, wheel inertias and axle loads are *per axle* (both wheels of the axle
together), torques are totals at the wheels, shares split a total between front and rear axle.

This module is deliberately free of CasADi (and of anything but the standard library) so that the
ECU can import it for its feed-forward without pulling in the plant's toolchain.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


# Value checks, shared with the FMU (which rejects bad parameters at fmi2ExitInitializationMode).
POSITIVE, NON_NEGATIVE, FRACTION = "positive", "non_negative", "fraction"
MODEL_CHOICE = "model_choice"  # 0 or 1: which of two model variants (see tyre_wheel_model)

# tyre_wheel_model's values: the rig's tyre and wheel (default), or the report's eqs. 5.4-5.6
TYRE_WHEEL_MODELS: dict[str, float] = {"rig": 0.0, "report": 1.0}


def _p(default: float, unit: str, description: str, check: str = POSITIVE) -> float:
    """A parameter field; unit, description and check feed the FMU's modelDescription.xml and C code."""
    return field(default=default, metadata={"unit": unit, "description": description, "check": check})


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the vehicle plant. All fields are floats in SI units."""

    # --- seed report, table 3.2 -------------------------------------------------------------
    mass_kg: float = _p(3000.0, "kg", "vehicle mass (table 3.2)")
    yaw_inertia_kgm2: float = _p(5113.0, "kg.m2", "yaw moment of inertia about the centre of gravity (table 3.2)")
    cornering_stiffness_front_Npr: float = _p(3.0e5, "N/rad", "cornering stiffness of the front axle (table 3.2)")
    cornering_stiffness_rear_Npr: float = _p(3.0e5, "N/rad", "cornering stiffness of the rear axle (table 3.2)")
    lf_m: float = _p(2.0, "m", "centre of gravity to front axle (table 3.2)")
    lr_m: float = _p(2.0, "m", "centre of gravity to rear axle (table 3.2)")

    # --- wheels and tyres (defaults) ----------------------------------------------------------
    wheel_radius_m: float = _p(0.35, "m", "effective rolling radius")
    wheel_inertia_front_kgm2: float = _p(2 * 1.5, "kg.m2", "spin inertia of the front axle's two wheels")
    wheel_inertia_rear_kgm2: float = _p(2 * 1.5, "kg.m2", "spin inertia of the rear axle's two wheels")
    longitudinal_slip_stiffness_front_N: float = _p(2.0e5, "N", "longitudinal slip stiffness of the front axle (N per unit slip)")
    longitudinal_slip_stiffness_rear_N: float = _p(2.0e5, "N", "longitudinal slip stiffness of the rear axle (N per unit slip)")
    friction_coefficient: float = _p(0.9, "", "peak tyre-road friction coefficient (dry asphalt)")
    dugoff_eps_r_spm: float = _p(0.015, "s/m", "Dugoff road adhesion reduction factor: mu_eff = mu (1 - eps_r v_s)", NON_NEGATIVE)
    cg_height_m: float = _p(0.65, "m", "centre of gravity height (documented; the model uses static axle loads)", NON_NEGATIVE)

    # --- resistances (defaults) ---------------------------------------------------------------
    air_density_kgpm3: float = _p(1.2, "kg/m3", "air density", NON_NEGATIVE)
    drag_area_m2: float = _p(0.8, "m2", "aerodynamic drag area c_d A", NON_NEGATIVE)
    rolling_resistance_coeff: float = _p(0.015, "", "rolling resistance coefficient (torque f_r F_z R per axle)", NON_NEGATIVE)
    gravity_mps2: float = _p(9.81, "m/s2", "gravitational acceleration")

    # --- actuators (defaults; steer_max_rad from table 4.3) -----------------------------------
    drive_torque_max_Nm: float = _p(4000.0, "N.m", "maximum total drive torque at the wheels")
    drive_share_front: float = _p(1.0, "", "share of the drive torque on the front axle (1 = front-wheel drive)", FRACTION)
    brake_torque_max_Nm: float = _p(12000.0, "N.m", "maximum total brake torque at the wheels")
    brake_share_front: float = _p(0.6, "", "share of the brake torque on the front axle", FRACTION)
    steer_max_rad: float = _p(0.7, "rad", "road-wheel steering angle limit (table 4.3)")
    steer_rate_max_radps: float = _p(1.0, "rad/s", "steering rate limit of the actuator")
    steer_time_constant_s: float = _p(0.05, "s", "time constant of the first-order steering actuator")

    # --- numerics ---------------------------------------------------------------------------
    # Below this speed the slip denominators are held at this value (smooth max), which keeps the
    # slips defined at standstill; with the default tyre and wheel data it also fixes the stiffest
    # wheel eigenvalue at about -R^2 C_x / (I_w v_reg) = -8.3e3 1/s.
    slip_regularisation_speed_mps: float = _p(1.0, "m/s", "speed below which slip denominators are held (smooth max)")

    # --- model variant (docs/vehicle_model.md, "The report's tyre and wheel model") --------------
    # 0: the rig's regularised Dugoff (driving-positive slip, (1 + s), mu falling with sliding
    # speed) on wheels that integrate omega; 1: the report's Modified Dugoff (eq. 5.4: (1 - s),
    # g_x and g_y) on its Delta-omega wheel model (eqs. 5.5-5.6). Last field, so p's layout
    # before it is unchanged.
    tyre_wheel_model: float = _p(0.0, "", "tyre and wheel model: 0 = the rig's (default), 1 = the report's eqs. 5.4-5.6",
                                 MODEL_CHOICE)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"VehicleParams.{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"VehicleParams.{f.name} must be finite, got {value!r}")
            # frozen dataclass: normalise ints to floats through object.__setattr__
            object.__setattr__(self, f.name, float(value))
        for f in dataclasses.fields(self):
            value, check = getattr(self, f.name), f.metadata["check"]
            if check == FRACTION and not 0.0 <= value <= 1.0:
                raise ValueError(f"VehicleParams.{f.name} must be in [0, 1], got {value}")
            if check == NON_NEGATIVE and value < 0.0:
                raise ValueError(f"VehicleParams.{f.name} must be >= 0, got {value}")
            if check == POSITIVE and value <= 0.0:
                raise ValueError(f"VehicleParams.{f.name} must be > 0, got {value}")
            if check == MODEL_CHOICE and value not in (0.0, 1.0):
                raise ValueError(f"VehicleParams.{f.name} must be 0 or 1 ({', '.join(f'{v:g} = {k}' for k, v in TYRE_WHEEL_MODELS.items())}), "
                                 f"got {value}")

    # --- derived quantities -------------------------------------------------------------------
    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    @property
    def static_axle_load_front_N(self) -> float:
        return self.mass_kg * self.gravity_mps2 * self.lr_m / self.wheelbase_m

    @property
    def static_axle_load_rear_N(self) -> float:
        return self.mass_kg * self.gravity_mps2 * self.lf_m / self.wheelbase_m

    @property
    def understeer_gradient_rads2pm(self) -> float:
        """K_us in delta = L/R + K_us * a_y (rad per m/s^2); 0 for the seed's neutral-steer data."""
        return self.mass_kg / self.wheelbase_m * (
            self.lr_m / self.cornering_stiffness_front_Npr - self.lf_m / self.cornering_stiffness_rear_Npr
        )

    @property
    def drive_torque_max_front_Nm(self) -> float:
        return self.drive_torque_max_Nm * self.drive_share_front

    @property
    def drive_torque_max_rear_Nm(self) -> float:
        return self.drive_torque_max_Nm * (1.0 - self.drive_share_front)

    @property
    def brake_torque_max_front_Nm(self) -> float:
        return self.brake_torque_max_Nm * self.brake_share_front

    @property
    def brake_torque_max_rear_Nm(self) -> float:
        return self.brake_torque_max_Nm * (1.0 - self.brake_share_front)

    @property
    def max_deceleration_mps2(self) -> float:
        """Friction-limited deceleration mu * g (static loads, peak friction, no ABS)."""
        return self.friction_coefficient * self.gravity_mps2

    # --- vector form ------------------------------------------------------------------------
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Field names in declaration order; this is the order of the model's parameter vector p."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def as_vector(self) -> list[float]:
        """Values in field_names() order (the CasADi model's p)."""
        return [getattr(self, name) for name in self.field_names()]

    @classmethod
    def units(cls) -> dict[str, str]:
        """Unit string per field ("" for dimensionless), as written to the FMU."""
        return {f.name: f.metadata["unit"] for f in dataclasses.fields(cls)}

    @classmethod
    def checks(cls) -> dict[str, str]:
        """Value check per field: POSITIVE, NON_NEGATIVE, FRACTION or MODEL_CHOICE."""
        return {f.name: f.metadata["check"] for f in dataclasses.fields(cls)}

    @classmethod
    def descriptions(cls) -> dict[str, str]:
        return {f.name: f.metadata["description"] for f in dataclasses.fields(cls)}

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self.field_names()}

    @classmethod
    def from_dict(cls, values: dict[str, float]) -> "VehicleParams":
        """Build from a mapping; unknown keys raise ValueError naming the key."""
        known = set(cls.field_names())
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown VehicleParams field(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)

    def replace(self, **changes: float) -> "VehicleParams":
        return dataclasses.replace(self, **changes)
