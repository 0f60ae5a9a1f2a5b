"""What the image determines: the correlation matrix of the fitted log-parameters and its
weakest directions, in words.

Standard errors of log-parameters are relative errors (err(sigma) / sigma). A direction u
(unit vector) of the log-parameters is determined to sqrt(u^T C u); the eigenvectors of
the covariance C are the directions determined best and worst. A direction is
**undetermined** when its standard error exceeds `UNDETERMINED` (0.3: the image fixes
that combination of coefficients to no better than 30%); a fit with an undetermined
direction is not reported as plainly "converged".

Per channel of each material, sigma_a and sigma_s are also read as a pair: the error of
the combination the image fixes best and of each one alone. When the worst combination
scales both together (same sign), the image fixes their ratio - the albedo - but not
their common scale, the diffusion length; when it moves them apart, the reverse.
"""

from __future__ import annotations

import numpy as np

UNDETERMINED = 0.3
"""Relative standard error along an eigen-direction of the covariance above which that
direction counts as undetermined."""


def _short(name: str) -> str:
    # "log_sigma_a[milk][B]" -> "milk sigma_a B"; "log_exposure[0]" -> "exposure 0"
    base, _, rest = name.partition("[")
    parts = [p.rstrip("]") for p in rest.split("[")]
    return " ".join([parts[0], base.removeprefix("log_")] + parts[1:]) if len(parts) > 1 else f"{base.removeprefix('log_')} {parts[0]}"


def _pct(x: float) -> str:
    if not np.isfinite(x):
        return "not at all (infinite error)"
    return f"{100 * x:.2g}%" if x < 10 else f"{x:.3g}x"


def correlation(cov: np.ndarray) -> np.ndarray:
    d = np.sqrt(np.maximum(np.diag(cov), 0))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / np.outer(d, d)
    return np.where(np.isfinite(c), c, np.nan)


def correlation_table(cov: np.ndarray, names) -> list[str]:
    short = [_short(n) for n in names]
    c = correlation(cov)
    w = max(len(s) for s in short)
    lines = ["correlation of the fitted log-parameters:"]
    lines.append(" " * (w + 2) + " ".join(f"{i:>6d}" for i in range(len(short))))
    for i, s in enumerate(short):
        lines.append(f"  {s:<{w}} " + " ".join("   nan" if np.isnan(v) else f"{v:6.2f}" for v in c[i]) + f"   ({i})")
    return lines


def undetermined_directions(cov: np.ndarray, names, threshold: float = UNDETERMINED) -> list[tuple[float, str]]:
    """(standard error, description) of every eigen-direction of `cov` whose standard
    error exceeds `threshold`, worst first."""
    short = [_short(n) for n in names]
    diag = np.diag(cov)
    out = []
    inf = ~np.isfinite(diag)
    for i in np.nonzero(inf)[0]:
        out.append((np.inf, f"{short[i]} (the Jacobian along it is noise only)"))
    ok = ~inf
    if ok.any():
        sub = cov[np.ix_(ok, ok)]
        w, V = np.linalg.eigh(0.5 * (sub + sub.T))
        names_ok = [s for s, o in zip(short, ok) if o]
        for lam, v in sorted(zip(w, V.T), key=lambda t: -t[0]):
            se = float(np.sqrt(max(lam, 0.0)))
            if se <= threshold:
                break
            order = np.argsort(-np.abs(v))
            terms = [f"{v[j]:+.2f} {names_ok[j]}" for j in order if abs(v[j]) >= 0.25][:4]
            out.append((se, " ".join(terms)))
    return out


def pair_lines(cov: np.ndarray, names, threshold: float = UNDETERMINED) -> list[str]:
    """Per material and channel: sigma_a and sigma_s together and separately."""
    idx = {n: i for i, n in enumerate(names)}
    lines = []
    mats = []
    for n in names:
        if n.startswith("log_sigma_a["):
            m = n[len("log_sigma_a["):].split("]")[0]
            if m not in mats:
                mats.append(m)
    for m in mats:
        for c in "RGB":
            ia, is_ = idx[f"log_sigma_a[{m}][{c}]"], idx[f"log_sigma_s[{m}][{c}]"]
            sub = cov[np.ix_([ia, is_], [ia, is_])]
            sa, ss = np.sqrt(max(sub[0, 0], 0)), np.sqrt(max(sub[1, 1], 0))
            if not (np.isfinite(sa) and np.isfinite(ss)):
                lines.append(f"{m} {c}: sigma_a to {_pct(sa)}, sigma_s' to {_pct(ss)}")
                continue
            w, V = np.linalg.eigh(0.5 * (sub + sub.T))
            best, worst = np.sqrt(max(w[0], 0)), np.sqrt(max(w[1], 0))
            vw = V[:, 1]
            rho = sub[0, 1] / (sa * ss) if sa > 0 and ss > 0 else 0.0
            text = f"{m} {c}: sigma_a to {_pct(sa)}, sigma_s' to {_pct(ss)} (correlation {rho:+.2f})"
            if abs(rho) > 0.8 or worst > threshold:
                if vw[0] * vw[1] > 0:
                    meaning = "the image fixes the albedo, not the diffusion length"
                else:
                    meaning = "the image fixes the diffusion length, not the albedo"
                text = (f"{m} {c}: sigma_a and sigma_s' determined together to {_pct(best)}, separately to "
                        f"{_pct(sa)} and {_pct(ss)}: {meaning}")
            lines.append(text)
    return lines


def determination_lines(cov: np.ndarray, names, threshold: float = UNDETERMINED) -> list[str]:
    lines = ["what the image determines (relative standard errors):"]
    lines += ["  " + s for s in pair_lines(cov, names, threshold)]
    und = undetermined_directions(cov, names, threshold)
    for se, desc in und:
        lines.append(f"  undetermined (error {_pct(se)} > {_pct(threshold)}): {desc}")
    return lines
