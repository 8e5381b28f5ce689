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

from .errors import QFTError
from .plant import PlantFamily, sample_parameters
from .problem import Problem, Sampling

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
        if omega.ndim != 1 or response.ndim != 2 or response.shape[1] != omega.size:
            raise ValueError(f"Templates: response must be (n_plants, {omega.size}), "
                             f"got {response.shape}")
        if params.ndim != 2 or params.shape[0] != response.shape[0] or \
                params.shape[1] != len(self.names):
            raise ValueError("Templates: parameters must be (n_plants, n_parameters)")
        if not 0 <= self.nominal_index < response.shape[0]:
            raise ValueError("Templates: nominal_index out of range")
        object.__setattr__(self, "omega", omega)
        object.__setattr__(self, "response", response)
        object.__setattr__(self, "parameters", params)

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
    n_unc = len(plant.uncertain)
    pts = sampling.resolved_points(n_unc)
    values = sample_parameters(plant.parameters, sampling.method, pts, sampling.seed)
    nominal = plant.nominal_values()
    match = np.flatnonzero(np.all(values == nominal[None, :], axis=1))
    if match.size:
        idx = int(match[0])
    else:
        values = np.vstack([values, nominal[None, :]])
        idx = values.shape[0] - 1
    return values, idx, sampling.describe(n_unc) if n_unc else "fixed plant (no uncertainty)"


def templates(problem: Problem, omega: np.ndarray | None = None, *,
              sampling: Sampling | None = None, values: np.ndarray | None = None,
              n_jobs: int = 1) -> Templates:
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
    n_jobs : int
        Workers for callable plants (joblib; -1 = all cores). The backend is
        taken from ``joblib.parallel_config`` if the caller set one.

    Returns
    -------
    Templates

    Raises
    ------
    QFTError
        If a plant's response is not finite at some frequency (a plant pole
        on the jω axis at a design frequency): move that frequency.
    """
    omega = problem.design_omega if omega is None else np.asarray(omega, dtype=float)
    if values is None:
        values, idx, how = plant_samples(problem, sampling)
    else:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        nominal = problem.plant.nominal_values()
        match = np.flatnonzero(np.all(values == nominal[None, :], axis=1))
        if match.size:
            idx = int(match[0])
        else:
            values = np.vstack([values, nominal[None, :]])
            idx = values.shape[0] - 1
        how = f"{values.shape[0]} given samples"
    response = family_response(problem.plant, values, omega, n_jobs=n_jobs)
    bad = ~np.isfinite(response) | (response == 0)
    if np.any(bad):
        i, j = np.argwhere(bad)[0]
        row = ", ".join(f"{k}={v:.6g}" for k, v in zip(problem.plant.names, values[i],
                                                        strict=True))
        kind = "zero" if np.isfinite(response[i, j]) else "infinite"
        raise QFTError(f"plant response is {kind} at ω = {omega[j]:g} rad/s for ({row}): a "
                       "plant zero or pole lies on the jω axis there; move that frequency")
    return Templates(omega, response, values, problem.plant.names, idx, how)


def family_response(plant: PlantFamily, values: np.ndarray, omega: np.ndarray, *,
                    n_jobs: int = 1, chunk: int = 200_000) -> np.ndarray:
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
    from .plant import ExpressionPlant

    return isinstance(plant, ExpressionPlant)
