"""The simulator's 20 thrown objects: physical parameters, coefficient sources, throw style.

Every object shares one force model (see :mod:`oipp_est.world.aero`): quadratic drag with an
angle-of-attack dependent coefficient, lift perpendicular to the relative velocity, Magnus lift,
a flutter force at a Strouhal-like frequency and pitch (attitude) dynamics. An object is a set
of coefficients for that model; a zero coefficient switches a term off. The angle-dependent
coefficients follow Hummel's frisbee fits (Hummel 2003, "Frisbee flight simulation and throw
biomechanics", UC Davis MSc thesis: C_L = C_L0 + C_La a, C_D = C_D0 + C_Da (a - a0)^2) extended
to all angles with the flat-plate shapes sin(a)cos(a) and sin^2(a) used for tumbling plates
(Andersen, Pesavento & Wang 2005, J. Fluid Mech. 541). Magnus lift grows with the spin
parameter S = r|w|/|v| with slope ~1.5 at small S and saturates near 0.3-0.4 (Sawicki, Hubbard &
Stronge 2003, Am. J. Phys. 71; Nathan 2008, Am. J. Phys. 76). Drag coefficients of bluff bodies
are textbook values (Hoerner 1965, "Fluid-Dynamic Drag"); shuttlecock drag from Cohen et al.
2015 (Proc. R. Soc. A 471). Where a coefficient is not from a source it is *tuned*: chosen so
that the simulated mean PDS and median vertical acceleration resemble the real recording of the
same or a similar object (``oipp world calibrate`` prints the comparison).

The seen / unseen lists are fixed: 15 seen objects for training, 5 unseen ones for the
generalisation test, each unseen object with a dynamically similar seen one (``similar_to``),
as the paper's pinwheel is similar to its boomerang.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ObjectSpec:
    """Physical parameters of one simulated object and the way it is thrown.

    Ranges ``(lo, hi)`` are sampled uniformly per throw by :mod:`oipp_est.world.sampler`.
    """

    name: str
    """Object name, snake_case."""
    kind: str
    """Dynamical family: ballistic, bluff, drag, magnus, disc, glider, plate, rotor."""
    source: str
    """Where the coefficients come from (reference or 'tuned to real <object>')."""
    mass: float
    """Mass, kg."""
    area: float
    """Aerodynamic reference area, m^2."""
    length: float
    """Reference length (diameter or chord), m; sets the flutter frequency."""
    cd0: float
    """Drag coefficient at the minimum-drag angle, -."""
    cd_alpha: float = 0.0
    """Drag growth: C_D = cd0 + cd_alpha sin^2(alpha - alpha0), -."""
    alpha0: float = 0.0
    """Angle of attack of minimum drag, rad."""
    cl0: float = 0.0
    """Lift coefficient at zero angle of attack, -."""
    cl_alpha: float = 0.0
    """Lift slope: C_L = cl0 + cl_alpha sin(alpha) cos(alpha), per rad at small alpha."""
    magnus_slope: float = 0.0
    """Magnus lift per unit spin parameter at small S, -."""
    magnus_max: float = 0.0
    """Saturation of the Magnus lift coefficient, -."""
    spin_radius: float = 0.0
    """Radius in the spin parameter S = r |w| / |v|, m."""
    spin: tuple[float, float] = (0.0, 0.0)
    """Spin rate range, rad/s."""
    spin_axis: tuple[float, float, float] = (0.0, -1.0, 0.0)
    """Spin axis in throw axes (forward, left, up); (0, -1, 0) is backspin."""
    spin_axis_spread: float = 0.0
    """Standard deviation of the random tilt of the spin axis, rad."""
    spin_decay: float = 5.0
    """Spin decay time constant, s."""
    pitch: tuple[float, float] = (0.0, 0.0)
    """Initial pitch relative to the launch elevation (initial angle of attack), rad."""
    pitch_rate: tuple[float, float] = (0.0, 0.0)
    """Initial pitch rate (tumbling) magnitude range, rad/s; its sign is random."""
    pitch_stiffness: float = 0.0
    """Pitch stiffness k: d2(theta)/dt2 = -k |v|^2 sin(alpha - alpha_trim) - c dtheta/dt, 1/m^2."""
    pitch_damping: float = 0.0
    """Pitch damping c, 1/s."""
    alpha_trim: float = 0.0
    """Trim angle of attack of the pitch dynamics, rad."""
    bank: tuple[float, float] = (0.0, 0.0)
    """Initial bank angle range (rotation of the lift direction about the flight axis), rad."""
    bank_rate: tuple[float, float] = (0.0, 0.0)
    """Bank rate range (precession of the lift direction), rad/s."""
    random_bank_sign: bool = False
    """Whether bank and bank rate get a random common sign per throw."""
    flutter: float = 0.0
    """Flutter force coefficient C_F (force k C_F |v|^2 sin(phase) along the lift direction), -."""
    strouhal: float = 0.0
    """Strouhal-like number: flutter frequency f = St |v| / length, -."""
    speed: tuple[float, float] = (5.0, 6.0)
    """Release speed range, m/s."""
    elevation: tuple[float, float] = (30.0, 40.0)
    """Launch elevation range, deg."""
    similar_to: str | None = None
    """For unseen objects: the dynamically similar seen object."""
    notes: str = field(default="", compare=False)
    """Free-text description of the object."""


def _deg(x: float) -> float:
    return float(np.deg2rad(x))


_SPECS: tuple[ObjectSpec, ...] = (
    # ---- dense, near-ballistic -------------------------------------------------------------
    ObjectSpec("ball", "magnus", "Hoerner C_D 0.5 (smooth sphere); Magnus: Sawicki 2003",
               mass=0.025, area=0.00353, length=0.067, cd0=0.5, magnus_slope=1.5, magnus_max=0.35,
               spin_radius=0.0335, spin=(20.0, 60.0), spin_axis_spread=0.5, speed=(5.4, 6.0),
               elevation=(28.0, 38.0), notes="tennis-sized ball, light backspin"),
    ObjectSpec("sand_can", "ballistic", "Hoerner C_D 0.9 (short cylinder)",
               mass=0.15, area=0.012, length=0.075, cd0=1.0, speed=(5.2, 5.8), elevation=(10.0, 26.0),
               notes="can filled with sand, thrown flat"),
    ObjectSpec("chip_star", "bluff", "Hoerner C_D 1.1 (cylinder with ribs); tuned to real chip_star",
               mass=0.08, area=0.01, length=0.09, cd0=1.1, pitch_rate=(2.0, 8.0), cd_alpha=0.3,
               speed=(5.6, 6.2), elevation=(38.0, 48.0), notes="crisp tube, slow end-over-end"),
    ObjectSpec("empty_bottle", "bluff", "Hoerner C_D 0.8 (cylinder side-on 1.0, end-on 0.8); tuned",
               mass=0.03, area=0.0035, length=0.2, cd0=0.8, cd_alpha=0.6, pitch_rate=(5.0, 15.0),
               speed=(5.6, 6.2), elevation=(28.0, 36.0), notes="empty PET bottle, tumbling"),
    # ---- drag-dominated ---------------------------------------------------------------------
    ObjectSpec("basket", "drag", "Hoerner C_D 1.2 (open hemisphere cup); tuned to real basket",
               mass=0.09, area=0.03, length=0.2, cd0=1.2, flutter=0.05, strouhal=0.2,
               speed=(6.6, 7.4), elevation=(22.0, 30.0), notes="light plastic basket"),
    ObjectSpec("styrofoam", "drag", "Hoerner C_D 0.9 (rough block); tuned to real styrofoam",
               mass=0.03, area=0.008, length=0.12, cd0=0.9, cd_alpha=0.4, pitch_rate=(3.0, 10.0),
               speed=(5.2, 6.0), elevation=(30.0, 38.0), notes="styrofoam block"),
    ObjectSpec("shuttlecock", "drag", "Cohen et al. 2015: C_D 0.6, terminal speed ~6.7 m/s",
               mass=0.005, area=0.0028, length=0.066, cd0=0.6, speed=(8.0, 10.0),
               elevation=(35.0, 45.0), notes="badminton shuttle, strongly drag-dominated"),
    ObjectSpec("spin_ball", "magnus", "foam ball, C_D 0.5; Magnus slope 1.5, saturation 0.35 (Nathan 2008)",
               mass=0.02, area=0.0064, length=0.09, cd0=0.5, magnus_slope=1.5, magnus_max=0.35,
               spin_radius=0.045, spin=(40.0, 90.0), spin_axis_spread=0.3, spin_decay=3.0,
               speed=(5.4, 6.2), elevation=(20.0, 30.0), notes="light foam ball with strong backspin"),
    # ---- plates: tumbling and fluttering -----------------------------------------------------
    ObjectSpec("cardboard", "plate", "flat plate C_L 2 sin cos, C_D 0.1 + 1.9 sin^2 (Andersen 2005); tuned",
               mass=0.05, area=0.02, length=0.15, cd0=0.15, cd_alpha=1.5, cl_alpha=1.0,
               pitch_rate=(10.0, 25.0), pitch=(-0.3, 0.3), speed=(5.0, 5.6), elevation=(36.0, 44.0),
               notes="cardboard square, tumbling"),
    ObjectSpec("carpet", "plate", "flat plate + flutter (St 0.15); tuned to real carpet",
               mass=0.08, area=0.06, length=0.25, cd0=0.25, cd_alpha=1.2, cl_alpha=1.6, cl0=0.3,
               pitch=(0.05, 0.25), pitch_stiffness=4.0, pitch_damping=6.0, alpha_trim=_deg(8.0),
               flutter=0.35, strouhal=0.15, speed=(4.8, 5.6), elevation=(12.0, 22.0),
               notes="small carpet tile, fluttering"),
    # ---- lifting discs ---------------------------------------------------------------------
    ObjectSpec("frisbee", "disc", "Hummel 2003: C_L0 0.15, C_La 1.4, C_D0 0.08, C_Da 2.72, a0 -4 deg",
               mass=0.175, area=0.057, length=0.27, cd0=0.08, cd_alpha=2.72, alpha0=_deg(-4.0),
               cl0=0.15, cl_alpha=1.4, pitch=(_deg(4.0), _deg(12.0)), bank=(-0.2, 0.2),
               bank_rate=(0.2, 0.6), speed=(5.6, 6.4), elevation=(8.0, 16.0),
               notes="hard 175 g disc, gyroscopically stable, slow roll"),
    ObjectSpec("soft_frisbee", "disc", "Hummel 2003 shapes, lower lift for a floppy disc; tuned",
               mass=0.06, area=0.045, length=0.24, cd0=0.12, cd_alpha=2.0, alpha0=_deg(-4.0),
               cl0=0.05, cl_alpha=0.4, pitch=(_deg(2.0), _deg(10.0)), bank=(-0.3, 0.3),
               bank_rate=(0.3, 1.0), random_bank_sign=True, flutter=0.05, strouhal=0.1,
               speed=(6.0, 7.0), elevation=(12.0, 20.0), notes="soft fabric disc"),
    # ---- gliders -----------------------------------------------------------------------------
    ObjectSpec("big_sized_plane", "glider", "thin-wing C_La ~ 2 pi x 0.5 (low aspect ratio); tuned",
               mass=0.02, area=0.05, length=0.3, cd0=0.15, cd_alpha=1.6, cl_alpha=3.0,
               pitch=(_deg(-2.0), _deg(6.0)), pitch_stiffness=12.0, pitch_damping=10.0,
               alpha_trim=_deg(6.0), bank=(-0.3, 0.3), random_bank_sign=True, bank_rate=(0.0, 0.6),
               speed=(4.2, 5.0), elevation=(-5.0, 10.0), notes="large paper plane, phugoid"),
    ObjectSpec("dart_plane", "glider", "dart paper plane, C_La 2.0, C_D0 0.05; tuned",
               mass=0.006, area=0.012, length=0.25, cd0=0.05, cd_alpha=1.5, cl_alpha=2.0,
               pitch=(_deg(-2.0), _deg(4.0)), pitch_stiffness=15.0, pitch_damping=12.0,
               alpha_trim=_deg(4.0), bank=(-0.2, 0.2), random_bank_sign=True, bank_rate=(0.0, 0.4),
               speed=(5.5, 6.5), elevation=(5.0, 15.0), notes="small dart plane, fast, shallow"),
    # ---- rotating objects ----------------------------------------------------------------------
    ObjectSpec("boomerang", "rotor", "spin-induced lift as constant C_L0 (Hess 1968 model); tuned",
               mass=0.04, area=0.03, length=0.3, cd0=0.25, cd_alpha=0.5, cl0=1.0, cl_alpha=0.5,
               pitch=(_deg(0.0), _deg(10.0)), bank=(_deg(50.0), _deg(70.0)), bank_rate=(-1.6, -0.8),
               flutter=0.15, strouhal=0.3, speed=(5.5, 6.5), elevation=(32.0, 42.0),
               notes="light boomerang, lift direction precessing"),
)

_UNSEEN: tuple[ObjectSpec, ...] = (
    ObjectSpec("pinwheel", "rotor", "boomerang model with larger flutter, lower lift; tuned",
               mass=0.03, area=0.03, length=0.2, cd0=0.35, cd_alpha=0.5, cl0=0.85, cl_alpha=0.4,
               pitch=(_deg(0.0), _deg(10.0)), bank=(_deg(40.0), _deg(65.0)), bank_rate=(-1.4, -0.6),
               flutter=0.25, strouhal=0.35, speed=(5.5, 6.5), elevation=(32.0, 42.0),
               similar_to="boomerang", notes="paper pinwheel, rotating lift direction"),
    ObjectSpec("fan", "plate", "carpet model with stronger flutter (St 0.2); tuned",
               mass=0.05, area=0.05, length=0.22, cd0=0.25, cd_alpha=1.2, cl_alpha=1.4, cl0=0.2,
               pitch=(0.05, 0.25), pitch_stiffness=4.0, pitch_damping=6.0, alpha_trim=_deg(6.0),
               flutter=0.45, strouhal=0.2, speed=(4.8, 5.6), elevation=(12.0, 22.0),
               similar_to="carpet", notes="folding paper fan, fluttering"),
    ObjectSpec("rain_visor", "plate", "cardboard model, curved plate with some camber lift; tuned",
               mass=0.06, area=0.02, length=0.2, cd0=0.15, cd_alpha=1.4, cl0=0.1, cl_alpha=0.9,
               pitch_rate=(8.0, 20.0), pitch=(-0.3, 0.3), speed=(5.4, 6.0), elevation=(38.0, 46.0),
               similar_to="cardboard", notes="plastic rain visor, tumbling"),
    ObjectSpec("flying_ring", "disc", "ring airfoil: Hummel shapes with C_D0 0.05 (Potts 2005); tuned",
               mass=0.1, area=0.05, length=0.3, cd0=0.05, cd_alpha=2.0, alpha0=_deg(-2.0),
               cl0=0.1, cl_alpha=1.2, pitch=(_deg(3.0), _deg(10.0)), bank=(-0.2, 0.2),
               bank_rate=(0.1, 0.5), speed=(5.6, 6.4), elevation=(10.0, 18.0),
               similar_to="frisbee", notes="aerobie-like flying ring"),
    ObjectSpec("paper_plane", "glider", "big_sized_plane model, smaller wing; tuned",
               mass=0.01, area=0.025, length=0.22, cd0=0.12, cd_alpha=1.6, cl_alpha=2.5,
               pitch=(_deg(-2.0), _deg(6.0)), pitch_stiffness=14.0, pitch_damping=10.0,
               alpha_trim=_deg(5.0), bank=(-0.3, 0.3), random_bank_sign=True, bank_rate=(0.0, 0.6),
               speed=(4.5, 5.5), elevation=(-5.0, 12.0), similar_to="big_sized_plane",
               notes="classic paper plane"),
)

SEEN_OBJECTS: tuple[str, ...] = tuple(s.name for s in _SPECS)
"""The 15 seen (training) objects, fixed order."""

UNSEEN_OBJECTS: tuple[str, ...] = tuple(s.name for s in _UNSEEN)
"""The 5 unseen (generalisation) objects, fixed order."""

CATALOGUE: dict[str, ObjectSpec] = {s.name: s for s in _SPECS + _UNSEEN}
"""Every object by name, seen first then unseen."""

SIMILAR: dict[str, str] = {s.name: s.similar_to for s in _UNSEEN if s.similar_to is not None}
"""Unseen object -> its dynamically similar seen object."""


def get_spec(name: str) -> ObjectSpec:
    """The catalogue entry of ``name``; raises KeyError listing the known names."""
    try:
        return CATALOGUE[name]
    except KeyError:
        raise KeyError(f"unknown simulated object {name!r}; known: {', '.join(CATALOGUE)}") from None
