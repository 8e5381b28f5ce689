"""Plant templates: P_i(jω) over parameter samples at given frequencies.

Expression plants are evaluated vectorized over all samples at once;
callable plants (a user function, a large state-space model) are evaluated
chunk by chunk with joblib. The joblib backend is whatever the caller sets
with ``joblib.parallel_config`` (loky processes by default, threads, or a
cluster backend such as dask), so no code change is needed to scale out.

Takes: a Problem (or a PlantFamily) and frequencies.  Returns: :class:`Templates`.

References
----------
Horowitz, I. (1993). Quantitative Feedback Design Theory (QFT). QFT Publications.
Borghesani, C., Chait, Y., Yaniv, O. (2003). The QFT Frequency Domain Control
Design Toolbox for use with MATLAB, user's guide (templates chapter).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import QFTError
from ..model.plant import PlantFamily, sample_parameters
from ..model.problem import Problem, Sampling

__all__ = ["Templates", "templates", "plant_samples"]


@dataclass(frozen=True)
class Templates:
    """Frequency responses of a sampled plant family.

    Attributes
    ----------
    omega : ndarray, shape (n_freq,) [rad/s]
    response : ndarray of complex, shape (n_plants, n_freq)
        P_i(jω), time delay included.
    parameters : ndarray, shape (n_plants, n_parameters)
        The parameter values of each sample.
    names : tuple of str, length n_parameters
    nominal_index : int
        Row of the nominal plant.
    sampling : str
        How the samples were drawn (for reports).
    """

    omega: np.ndarray
    response: np.ndarray
    parameters: np.ndarray
    names: tuple[str, ...]
    nominal_index: int
    sampling: str = ""

    def __post_init__(self) -> None:
        omega = np.asarray(self.omega, dtype=float)
        response = np.asarray(self.response, dtype=complex)
        params = np.asarray(self.parameters, dtype=float)
        names = tuple(self.names)
        if omega.ndim != 1 or omega.size == 0:
            raise ValueError(f"Templates: omega must be a non-empty 1-D array, got shape "
                             f"{omega.shape}")
        if response.ndim != 2 or response.shape[1] != omega.size or response.shape[0] == 0:
            raise ValueError(f"Templates: response must be (n_plants >= 1, {omega.size}), "
                             f"got {response.shape}")
        if params.ndim != 2 or params.shape != (response.shape[0], len(names)):
            raise ValueError(f"Templates: parameters must be ({response.shape[0]}, "
                             f"{len(names)}) = (n_plants, n_parameters), got {params.shape}")
        if not all(isinstance(k, str) for k in names):
            raise ValueError("Templates: names must be strings")
        if isinstance(self.nominal_index, bool) or \
                not isinstance(self.nominal_index, int | np.integer):
            raise ValueError(f"Templates: nominal_index must be an integer, got "
                             f"{self.nominal_index!r}")
        if not 0 <= self.nominal_index < response.shape[0]:
            raise ValueError(f"Templates: nominal_index {self.nominal_index} out of range "
                             f"[0, {response.shape[0]})")
        if not np.all(np.isfinite(omega)):
            raise ValueError("Templates: omega must be finite")
        if not np.all(np.isfinite(params)):
            raise ValueError("Templates: parameters must be finite")
        bad = np.argwhere(~np.isfinite(response))
        if bad.size:
            i, j = bad[0]
            raise ValueError(f"Templates: response of plant {i} is not finite at "
                             f"ω = {omega[j]:g} rad/s")
        object.__setattr__(self, "omega", omega)
        object.__setattr__(self, "response", response)
        object.__setattr__(self, "parameters", params)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "nominal_index", int(self.nominal_index))

    @property
    def n_plants(self) -> int:
        return self.response.shape[0]

    @property
    def nominal(self) -> np.ndarray:
        """P0(jω), shape (n_freq,)."""
        return self.response[self.nominal_index]

    def relative(self) -> np.ndarray:
        """P_i(jω)/P0(jω), shape (n_plants, n_freq): the template as the bounds see it."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.response / self.nominal[None, :]

    def mag_db(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return 20.0 * np.log10(np.abs(self.response))

    def phase_deg(self) -> np.ndarray:
        """Unwrapped along the plant axis around the nominal, shape (n_plants, n_freq)."""
        rel = np.angle(self.relative(), deg=True)
        nominal = np.rad2deg(np.unwrap(np.angle(self.nominal)))
        return nominal[None, :] + rel


def plant_samples(problem: Problem, sampling: Sampling | None = None
                  ) -> tuple[np.ndarray, int, str]:
    """Parameter samples for the design templates, nominal appended.

    Returns (values (n, n_parameters), nominal_index, description).
    """
    sampling = sampling or problem.sampling
    plant = problem.plant
    cases = plant.cases()
    if cases is not None:  # a measured family: its cases are its plants
        return cases, int(np.flatnonzero(np.all(cases == plant.nominal_values(), axis=1))[0]), \
            f"every measured case ({cases.shape[0]})"
    n_unc = len(plant.uncertain)
    pts = sampling.resolved_points(n_unc)
    values = sample_parameters(plant.parameters, sampling.method, pts, sampling.seed)
    values, idx = _with_nominal(values, plant.nominal_values())
    return values, idx, sampling.describe(n_unc) if n_unc else "fixed plant (no uncertainty)"


def templates(problem: Problem, omega: np.ndarray | None = None, *,
              sampling: Sampling | None = None, values: np.ndarray | None = None,
              n_jobs: int | None = 1) -> Templates:
    """Compute the plant templates.

    Parameters
    ----------
    problem : Problem
    omega : ndarray, shape (n_freq,) [rad/s], optional
        Default: the problem's design frequencies.
    sampling : Sampling, optional
        Default: the problem's ``[templates]`` settings.
    values : ndarray, shape (n, n_parameters), optional
        Explicit parameter samples (the nominal is appended if absent).
    n_jobs : int or None
        Workers for callable plants (joblib: 1 = this process, -1 = every
        worker of the backend, None = the ``n_jobs`` of
        ``joblib.parallel_config``). The backend is always the one
        ``joblib.parallel_config`` selects (loky processes by default); it is
        never overridden here. Expression plants are vectorized and ignore it.

    Returns
    -------
    Templates

    Raises
    ------
    QFTError
        If a plant's response is infinite or zero at some frequency (a plant
        pole or zero on the jω axis at that frequency; the message names it):
        move that frequency. Also for malformed ``omega`` or ``values``.
    """
    if omega is None:
        omega = problem.design_omega
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    if omega.ndim != 1 or omega.size == 0 or not np.all(np.isfinite(omega)) or \
            np.any(omega < 0):
        raise QFTError("template frequencies must be a non-empty 1-D array of finite "
                       "values >= 0 rad/s")
    if values is None:
        values, idx, how = plant_samples(problem, sampling)
    else:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        n_par = len(problem.plant.parameters)
        if values.ndim != 2 or values.shape[1] != n_par:
            raise QFTError(f"values must have shape (n, {n_par}) (one column per parameter "
                           f"{', '.join(problem.plant.names)}), got {values.shape}")
        values, idx = _with_nominal(values, problem.plant.nominal_values())
        how = f"{values.shape[0]} given samples"
    response = family_response(problem.loop_plant, values, omega, n_jobs=n_jobs)
    bad = ~np.isfinite(response) | (response == 0)
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        row = ", ".join(f"{k}={v:.6g}" for k, v in zip(problem.plant.names, values[i],
                                                        strict=True))
        what = "zero" if np.isfinite(response[i, j]) else "pole"
        raise QFTError(f"plant response is {'zero' if what == 'zero' else 'infinite'} at "
                       f"ω = {omega[j]:g} rad/s for ({row}): a plant {what} lies on the jω "
                       "axis there; move that frequency")
    return Templates(omega, response, values, problem.plant.names, idx, how)


def _with_nominal(values: np.ndarray, nominal: np.ndarray) -> tuple[np.ndarray, int]:
    """The row of ``values`` equal to ``nominal``, appended when absent."""
    match = np.flatnonzero(np.all(values == nominal[None, :], axis=1))
    if match.size:
        return values, int(match[0])
    return np.vstack([values, nominal[None, :]]), values.shape[0]


def family_response(plant: PlantFamily, values: np.ndarray, omega: np.ndarray, *,
                    n_jobs: int | None = 1, chunk: int = 200_000) -> np.ndarray:
    """P_i(jω) as one complex array (n, n_freq); chunked to bound memory."""
    out = np.empty((values.shape[0], np.asarray(omega).size), dtype=complex)
    step = max(1, chunk // max(1, np.asarray(omega).size))
    if not _is_vectorized(plant):
        step = values.shape[0]
    for start in range(0, values.shape[0], step):
        part = plant.response(values[start:start + step], omega, n_jobs=n_jobs)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[start:start + step] = part.num / part.den
    return out


def _is_vectorized(plant: PlantFamily) -> bool:
    from ..model.plant import ExpressionPlant
    from ..model.sampled import SampledPlant

    return isinstance(plant, ExpressionPlant | SampledPlant)
