"""Persistence of fitted TaskMPs: versioned ``.npz`` model files (no pickle) with a content hash.

:meth:`TaskMP.save <taskmp_drake.taskmp.TaskMP.save>` and :meth:`TaskMP.load
<taskmp_drake.taskmp.TaskMP.load>` delegate here. A file is written atomically
(``fileio.atomic_open``) and every field read back is checked: format and version, the types of
the header fields, array shapes and dtypes, finiteness, the weights, symmetric positive definite
covariances, the optional span structure and the SHA-256 content hash of every array. The same
parameter checks serve :meth:`TaskMP.from_parameters <taskmp_drake.taskmp.TaskMP.from_parameters>`.
"""

import json
import os
import zipfile
import zlib

import numpy as np
from sklearn.utils.validation import check_is_fitted

from taskmp_drake.fileio import atomic_open, content_digest
from taskmp_drake.gaussian import factorize

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "ModelFileError", "install_parameters", "load_model",
           "save_model"]

FORMAT_NAME = "taskmp_drake.TaskMP"
FORMAT_VERSION = 1

# optional: the span structure of a projected fit (``weight_basis_``), see TaskMP.low_rank
_SPAN_KEYS = ("weight_basis_", "weight_offset_")

_ARRAY_KEYS = (
    "weights_",
    "gate_means_",
    "gate_covariances_",
    "betas_",
    "expert_covariances_",
    "log_likelihood_history_",
    "q_history_",
)


#: largest |sum(weights) - 1| accepted for the gate priors
WEIGHT_SUM_TOL = 1e-9
#: largest asymmetry of a covariance, relative to max(1, its largest entry)
SYMMETRY_RTOL = 1e-12
#: largest |V^T V - I| entry accepted for a saved weight basis
ORTHONORMAL_TOL = 1e-10
#: largest deviation from the saved span structure, relative to max(1, the largest entry)
SPAN_RTOL = 1e-8


class ModelFileError(Exception):
    """A problem found in a model file or a parameter set (reported as ValueError)."""


def save_model(model, path: str | os.PathLike):
    """Save a fitted model as a versioned ``.npz`` file (no pickle), atomically.

    Format ``taskmp_drake.TaskMP`` version 1: an uncompressed npz holding

    - ``header``: a 0-d unicode array with a JSON object ``{"format":
      "taskmp_drake.TaskMP", "version": 1, "params": get_params() (random_state only if it
      is an int or None, else null), "n_features_in": dx, "n_outputs": dw,
      "n_components": K, "converged": bool, "n_iter": int, "lower_bound": float,
      "y_1d": bool}`` (``y_1d`` optional, default false);
    - float64 arrays ``weights_`` (K,), ``gate_means_`` (K, dx), ``gate_covariances_``
      (K, dx, dx), ``betas_`` (K, dw, dx+1), ``expert_covariances_`` (K, dw, dw),
      ``log_likelihood_history_`` (T,), ``q_history_`` (T,);
    - optional, for a fit in the span of its data (``weight_basis_`` not None): arrays
      ``weight_basis_`` (dw, p), ``weight_offset_`` (dw,) and ``"null_variance"`` in the header;
    - ``"sha256"`` in the header: :func:`taskmp_drake.fileio.content_digest` of every array,
      checked on load (a finite, valid edit of an array is refused too).

    The bytes go to a temporary file in the target's folder, fsynced, then renamed over
    ``path`` (``fileio.atomic_open``): a kill at any moment leaves the old file or the new one.

    Parameters
    ----------
    model : fitted TaskMP
    path : str or path-like
        Written exactly as given (no ``.npz`` suffix is added).
    """
    check_is_fitted(model, "betas_")
    params = model.get_params()
    rs = params["random_state"]
    if not (rs is None or isinstance(rs, (int, np.integer))):
        params["random_state"] = None
    elif rs is not None:
        params["random_state"] = int(rs)
    header = dict(
        format=FORMAT_NAME,
        version=FORMAT_VERSION,
        params=params,
        n_features_in=int(model.n_features_in_),
        n_outputs=int(model.n_outputs_),
        n_components=int(model.n_components_),
        converged=bool(model.converged_),
        n_iter=int(model.n_iter_),
        lower_bound=float(model.lower_bound_) if np.isfinite(model.lower_bound_) else None,
        y_1d=bool(getattr(model, "_y_1d", False)),
    )
    arrays = {key: np.asarray(getattr(model, key), dtype=float) for key in _ARRAY_KEYS}
    if getattr(model, "weight_basis_", None) is not None:
        header["null_variance"] = float(model.null_variance_)
        arrays["weight_basis_"] = np.asarray(model.weight_basis_, dtype=float)
        arrays["weight_offset_"] = np.asarray(model.weight_offset_, dtype=float)
    header["sha256"] = content_digest(arrays)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(header)), **arrays)


def load_model(cls, path: str | os.PathLike):
    """Load a model written by :func:`save_model`, checking everything it reads.

    Parameters
    ----------
    cls : type
        The estimator class to build (``TaskMP`` or a subclass).
    path : str or path-like

    Returns
    -------
    model : TaskMP

    Raises
    ------
    ValueError
        Naming the file and the problem, if the file is missing, empty, truncated or
        corrupted, not a ``taskmp_drake.TaskMP`` file, of another version, or holds
        parameters that are inconsistent in shape, not finite, not real, with weights that
        are negative or do not sum to one, or covariances that are not symmetric positive
        definite.
    """
    try:
        return _load(cls, path)
    except ModelFileError as exc:
        raise ValueError(f"{path!s}: {exc}") from None
    except (OSError, EOFError, KeyError, TypeError, ValueError, zipfile.BadZipFile,
            zlib.error, UnicodeError) as exc:
        raise ValueError(
            f"{path!s} is not a readable {FORMAT_NAME} .npz file ({type(exc).__name__}: {exc})"
        ) from None


def _load(cls, path):
    data = np.load(path, allow_pickle=False)
    if not hasattr(data, "files"):
        raise ModelFileError(f"holds a single array, not a {FORMAT_NAME} .npz archive")
    with data:
        if "header" not in data.files:
            raise ModelFileError(f"has no 'header' entry: not a {FORMAT_NAME} file")
        raw = data["header"]
        if raw.shape != () or raw.dtype.kind != "U":
            raise ModelFileError("header is not a 0-d unicode array")
        try:
            header = json.loads(str(raw[()]))
        except ValueError as exc:
            raise ModelFileError(f"header is not valid JSON ({exc})") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
            fmt = header.get("format") if isinstance(header, dict) else None
            raise ModelFileError(f"is a {fmt!r} file, expected format {FORMAT_NAME!r}")
        if header.get("version") != FORMAT_VERSION:
            raise ModelFileError(
                f"is {FORMAT_NAME} version {header.get('version')!r}; this code "
                f"reads version {FORMAT_VERSION} only"
            )
        missing = [k for k in _ARRAY_KEYS if k not in data.files]
        if missing:
            raise ModelFileError(f"lacks arrays {missing}")
        arrays = {}
        for k in _ARRAY_KEYS:
            a = data[k]
            if a.dtype != np.float64:
                raise ModelFileError(f"{k} has dtype {a.dtype}, expected float64")
            arrays[k] = np.array(a)
        for k in _SPAN_KEYS:
            if k in data.files:
                if data[k].dtype != np.float64:
                    raise ModelFileError(f"{k} has dtype {data[k].dtype}, expected float64")
                arrays[k] = np.array(data[k])
    model = _from_header(cls, header)
    K, dx, dw = (header[k] for k in ("n_components", "n_features_in", "n_outputs"))
    # a model built by from_parameters has no history (and a null lower bound)
    T = 0 if np.isnan(header["lower_bound"]) else header["n_iter"] + 1
    if T == 0 and arrays["log_likelihood_history_"].size:
        raise ModelFileError("header 'lower_bound' is null but the file holds a fit history")
    for key in ("log_likelihood_history_", "q_history_"):
        if arrays[key].shape != (T,):
            raise ModelFileError(f"{key} has shape {arrays[key].shape}, expected {(T,)}")
        if not np.all(np.isfinite(arrays[key])):
            raise ModelFileError(f"{key} contains NaN or inf")
    install_parameters(model, arrays, K, dx, dw)
    model.rank_ = dw
    if "weight_basis_" in arrays:
        _install_span(model, arrays, header.get("null_variance"))
    model._y_1d = header["y_1d"]
    model.converged_ = header["converged"]
    model.n_iter_ = header["n_iter"]
    model.lower_bound_ = header["lower_bound"]
    model.log_likelihood_history_ = arrays["log_likelihood_history_"]
    model.q_history_ = arrays["q_history_"]
    if "sha256" not in header:
        raise ModelFileError("header has no content hash 'sha256'; save the model again")
    if header["sha256"] != content_digest(arrays):
        raise ModelFileError("content hash mismatch: its arrays were changed after it was saved")
    return model


def _from_header(cls, header):
    """The unfitted model of a header, with every field's type checked."""
    params = header.get("params")
    if not isinstance(params, dict):
        raise ModelFileError("header 'params' is not an object")
    unknown = set(params) - set(cls._get_param_names())
    if unknown:
        raise ModelFileError(f"header 'params' has unknown names {sorted(unknown)}")
    for key in ("n_components", "n_features_in", "n_outputs", "n_iter"):
        v = header.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "n_iter" else 1):
            raise ModelFileError(f"header {key!r} must be a positive integer, got {v!r}")
    for key in ("converged", "y_1d"):
        header.setdefault("y_1d", False)
        if not isinstance(header.get(key), bool):
            raise ModelFileError(f"header {key!r} must be true or false, got {header.get(key)!r}")
    lb = header.get("lower_bound")
    if lb is not None and (isinstance(lb, bool) or not isinstance(lb, (int, float))
                           or not np.isfinite(lb)):
        raise ModelFileError(f"header 'lower_bound' must be a finite number or null, got {lb!r}")
    header["lower_bound"] = np.nan if lb is None else float(lb)
    model = cls(**params)
    try:
        model._check_params(header["n_components"])
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"header 'params' are invalid: {exc}") from None
    return model


def install_parameters(model, arrays, K, dx, dw):
    """Check parameter arrays (shapes, finiteness, weights, SPD covariances) and set them."""
    expected = {
        "weights_": (K,),
        "gate_means_": (K, dx),
        "gate_covariances_": (K, dx, dx),
        "betas_": (K, dw, dx + 1),
        "expert_covariances_": (K, dw, dw),
    }
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise ModelFileError(f"{key} has shape {arrays[key].shape}, expected {shape}")
        if not np.all(np.isfinite(arrays[key])):
            raise ModelFileError(f"{key} contains NaN or inf")
    w = arrays["weights_"]
    if np.any(w < 0) or abs(w.sum() - 1.0) > WEIGHT_SUM_TOL:
        raise ModelFileError(f"weights_ must be non-negative and sum to one, sum {w.sum()!r}")
    factors = {}
    for key in ("gate_covariances_", "expert_covariances_"):
        c = arrays[key]
        asym = np.max(np.abs(c - np.swapaxes(c, 1, 2)))
        if asym > SYMMETRY_RTOL * max(1.0, float(np.max(np.abs(c)))):
            raise ModelFileError(f"{key} is not symmetric (max asymmetry {asym:.3e})")
        try:
            factors[key] = factorize(key, c)
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
    model._set_parameters(
        dict(
            weights=w,
            gate_means=arrays["gate_means_"],
            gate_covs=arrays["gate_covariances_"],
            gate_chol=factors["gate_covariances_"][0],
            gate_prec=factors["gate_covariances_"][1],
            betas=arrays["betas_"],
            expert_covs=arrays["expert_covariances_"],
            expert_chol=factors["expert_covariances_"][0],
            expert_prec=factors["expert_covariances_"][1],
        )
    )
    model.n_features_in_ = dx
    model.n_outputs_ = dw
    model.weight_basis_, model.null_variance_, model.weight_offset_ = None, None, None


def _install_span(model, arrays, nu):
    """Check and set the optional span structure of a saved projected fit."""
    V, off = arrays.get("weight_basis_"), arrays.get("weight_offset_")
    dw = model.n_outputs_
    if V is None or off is None or V.ndim != 2 or V.shape[0] != dw or not 0 < V.shape[1] < dw:
        raise ModelFileError("weight_basis_ (dw, p) with 0 < p < dw and weight_offset_ (dw,) go together")
    if off.shape != (dw,) or not (np.all(np.isfinite(V)) and np.all(np.isfinite(off))):
        raise ModelFileError("weight_offset_ must be a finite (dw,) array and weight_basis_ finite")
    if isinstance(nu, bool) or not isinstance(nu, (int, float)) or not np.isfinite(nu) or nu <= 0:
        raise ModelFileError(f"header 'null_variance' must be a positive number, got {nu!r}")
    if np.max(np.abs(V.T @ V - np.eye(V.shape[1]))) > ORTHONORMAL_TOL:
        raise ModelFileError("weight_basis_ is not orthonormal")
    # the structure a product relies on: Sigma_k = V S V^T + nu (I - V V^T), means in off + span
    N = np.eye(dw) - V @ V.T
    scale = max(1.0, float(np.max(np.abs(model.expert_covariances_))))
    if (np.max(np.abs(N @ model.expert_covariances_ @ N - nu * N)) > SPAN_RTOL * scale
            or np.max(np.abs(N @ model.expert_covariances_ @ V)) > SPAN_RTOL * scale):
        raise ModelFileError("expert_covariances_ do not have the saved span structure")
    bscale = max(1.0, float(np.max(np.abs(model.betas_))))
    if (np.max(np.abs(N @ model.betas_[:, :, :-1])) > SPAN_RTOL * bscale
            or np.max(np.abs(N @ model.betas_[:, :, -1:] - off[None, :, None])) > SPAN_RTOL * bscale):
        raise ModelFileError("betas_ do not have the saved span structure")
    model.weight_basis_, model.null_variance_, model.weight_offset_ = V, float(nu), off
    model.rank_ = V.shape[1]
