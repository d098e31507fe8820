"""Batch simulation of truth flights and their motion-capture measurements.

``simulate(names, n_throws, seed, config)`` draws ``n_throws`` throws of each named object
(:mod:`oipp_est.world.sampler`), integrates all of them as one vectorised batch (chunks of
``config.batch_size`` throws, :mod:`oipp_est.world.integrate`), and measures each flight with
the sensor model (:mod:`oipp_est.world.sensor`). Truth p / v / a stay at the uniform stamps.

Randomness: each object draws from its own stream, ``SeedSequence([seed, crc32(name)])``
spawned into throw, gust and sensor streams, so the throws of an object depend only on the
seed and the object (not on which other objects are simulated alongside).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from oipp_est.progress import progress as bar_of
from oipp_est.types import Trajectory
from oipp_est.world.aero import ForceParams
from oipp_est.world.catalogue import get_spec
from oipp_est.world.integrate import FlightBatch, IntegratorConfig, integrate
from oipp_est.world.sampler import ThrowConfig, sample_gust, sample_throws
from oipp_est.world.sensor import SensorConfig, measure


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a simulated dataset besides the objects, counts and seed."""

    throw: ThrowConfig = field(default_factory=ThrowConfig)
    """Release geometry, air density and gust."""
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    """RK4 step and stopping rule."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """Motion-capture model."""
    batch_size: int = 2000
    """Throws integrated together in one vectorised batch, -."""

    def to_dict(self) -> dict:
        """Plain nested dict (JSON-ready) of every field."""
        return asdict(self)


@dataclass(frozen=True)
class TruthFlights:
    """Truth flights of a batch of throws, with what is needed to measure them again.

    Attributes
    ----------
    names : list of str
        Object of each throw, length B.
    throw_ids : (B,) int
        Index of each throw within its object.
    flights : FlightBatch
        States on the half-sample grid.
    n_samples : (B,) int
        Number of uniform stamps of each flight (ends at the first sample below the stop height).
    """

    names: list[str]
    throw_ids: np.ndarray
    flights: FlightBatch
    n_samples: np.ndarray

    def truth(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (N,) s and truth p, v, a (N, 3) of throw ``i`` at the uniform stamps."""
        n = int(self.n_samples[i])
        pv = self.flights.pv[i, : 2 * n - 1 : 2]
        return np.arange(n) * 2.0 * self.flights.half_dt, pv[:, 0:3], pv[:, 3:6], self.flights.acc[i, :n]

    def half_grid(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Truth positions and velocities (2N - 1, 3) of throw ``i`` on the half-sample grid."""
        n = int(self.n_samples[i])
        pv = self.flights.pv[i, : 2 * n - 1]
        return pv[:, 0:3], pv[:, 3:6]


def object_streams(seed: int, name: str) -> list[np.random.Generator]:
    """The throw, gust and sensor generators of one object for ``seed``."""
    seq = np.random.SeedSequence([int(seed), zlib.crc32(name.encode())])
    return [np.random.default_rng(s) for s in seq.spawn(3)]


def _seed_of(seed: int | np.random.Generator) -> int:
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(0, 2**31 - 1))
    return int(seed)


def simulate_truth(names: Sequence[str], n_throws: int, seed: int | np.random.Generator = 0,
                   config: WorldConfig | None = None, progress: bool = False) -> TruthFlights:
    """Integrate ``n_throws`` throws of each named object (no measurement).

    Parameters
    ----------
    names : sequence of str
        Catalogue names.
    n_throws : int
        Throws per object.
    seed : int or numpy.random.Generator
        Seed of the per-object streams (a Generator gives one integer seed).
    config : WorldConfig or None
        Simulation settings (defaults when None).
    progress : bool
        Show a tqdm bar over the integrated throws.
    """
    config = config or WorldConfig()
    seed = _seed_of(seed)
    inits, params, gusts, owners, ids = [], [], [], [], []
    half_dt = config.integrator.sample_period / 2.0
    points = int(np.ceil(config.integrator.max_time / half_dt)) + 1
    for name in names:
        throw_rng, gust_rng, _ = object_streams(seed, name)
        y0, par = sample_throws(get_spec(name), n_throws, throw_rng, config.throw)
        inits.append(y0)
        params.append(par)
        gusts.append(sample_gust(n_throws, points, half_dt, gust_rng, config.throw))
        owners += [name] * n_throws
        ids.append(np.arange(n_throws))
    y0_all = np.concatenate(inits)
    par_all = ForceParams.concat(params)
    wind_all = None if gusts[0] is None else np.concatenate(gusts)
    batches = []
    total = y0_all.shape[0]
    with bar_of(total=total, desc="simulate", unit="throw", enabled=progress) as bar:
        for lo in range(0, total, config.batch_size):
            sl = slice(lo, min(lo + config.batch_size, total))
            sub = ForceParams(**{f: getattr(par_all, f)[sl] for f in ForceParams.__dataclass_fields__})
            wind = None if wind_all is None else wind_all[sl]
            batches.append(integrate(y0_all[sl], sub, config.integrator, wind))
            bar.update(sl.stop - sl.start)
    width = max(b.pv.shape[1] for b in batches)
    pv = np.concatenate([_pad(b.pv, width) for b in batches])
    acc = np.concatenate([_pad(b.acc, (width + 1) // 2) for b in batches])
    n_half = np.concatenate([b.n_half for b in batches])
    flights = FlightBatch(half_dt, pv, acc, n_half)
    return TruthFlights(owners, np.concatenate(ids), flights, (n_half + 1) // 2)


def _pad(a: np.ndarray, width: int) -> np.ndarray:
    """Pad the time axis of ``a (B, M, n)`` to ``width`` by repeating the last point."""
    if a.shape[1] == width:
        return a
    return np.concatenate([a, np.repeat(a[:, -1:], width - a.shape[1], axis=1)], axis=1)


def measure_truth(truth: TruthFlights, seed: int | np.random.Generator = 0,
                  sensor: SensorConfig | None = None, source: str = "sim") -> list[Trajectory]:
    """Measure every truth flight with the sensor model, returning trajectories with truth.

    Parameters
    ----------
    truth : TruthFlights
        Integrated flights.
    seed : int or numpy.random.Generator
        Seed of the per-object sensor streams (same convention as :func:`simulate_truth`).
    sensor : SensorConfig or None
        Measurement model (default SensorConfig()).
    source : str
        ``Trajectory.source`` of the results.
    """
    sensor = sensor or SensorConfig()
    seed = _seed_of(seed)
    streams: dict[str, np.random.Generator] = {}
    out = []
    for i, name in enumerate(truth.names):
        if name not in streams:
            streams[name] = object_streams(seed, name)[2]
        t_all, p_true, v_true, a_true = truth.truth(i)
        p_half, v_half = truth.half_grid(i)
        t, p, kept = measure(p_half, v_half, t_all.size, streams[name], sensor)
        out.append(Trajectory(t=t, p=p, object_name=name, throw_id=int(truth.throw_ids[i]), copy_id=0,
                              source=source, p_true=p_true[kept], v_true=v_true[kept], a_true=a_true[kept]))
    return out


def simulate(names: Sequence[str], n_throws: int, seed: int | np.random.Generator = 0,
             config: WorldConfig | None = None, progress: bool = False) -> list[Trajectory]:
    """Simulate and measure ``n_throws`` throws of each named object.

    Returns trajectories (object by object, throw ids 0..n_throws-1, copy 0, source "sim")
    carrying the measured positions and the truth p, v, a at the kept stamps.
    """
    config = config or WorldConfig()
    seed = _seed_of(seed)
    truth = simulate_truth(names, n_throws, seed, config, progress)
    return measure_truth(truth, seed, config.sensor)
