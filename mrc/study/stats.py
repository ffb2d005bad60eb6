"""The statistics of a reader study (docs/STUDY.md), from SciPy, statsmodels and pingouin.

Every function takes the study's grades as a table (:meth:`mrc.study.store.Study.grade_rows`
as a pandas DataFrame: ``reader``, ``case``, ``method``, ``showing`` "first" or "repeat",
``imported``, ``grade`` 0-5, ``fit_for_use`` True/False/None). Imported grades (review
files, unblinded) are left out of every statistic; the repeats count only for the
intra-reader agreement.

- :func:`method_summary`: per method the mean grade over cases (each case the mean of its
  readers) with a t confidence interval (``scipy.stats``), and the fit-for-use rate over
  every reader's answer with a Wilson interval (``statsmodels``);
- :func:`pairwise_tests`: each pair of methods compared over the cases graded for both, by
  the Wilcoxon signed-rank test of the per-case mean grades (``scipy.stats.wilcoxon``),
  Holm-adjusted for the number of pairs (``statsmodels``);
- :func:`inter_reader`: for two readers the weighted Cohen's kappa (quadratic and linear
  weights over the 11 grade steps, ``statsmodels``); for two or more the intraclass
  correlation ICC(A,1) and ICC(A,k), two-way random, absolute agreement
  (``pingouin.intraclass_corr``), over the (case, method) items every reader graded; and
  Fleiss' kappa of fit for use;
- :func:`intra_reader`: per reader the quadratic weighted kappa between a case's first
  grading and its repeat, and over all readers the ICC(A,1) of the two gradings.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats as sps

__all__ = [
    "GRADE_LEVELS",
    "grades_frame",
    "icc",
    "inter_reader",
    "intra_reader",
    "method_summary",
    "pairwise_tests",
    "weighted_kappa",
]

#: The 11 steps of the 0-5 scale (kappa's categories, equally spaced).
GRADE_LEVELS = tuple(k / 2 for k in range(11))
_MIN_ICC_ITEMS = 5


@contextmanager
def _quiet() -> Iterator[None]:
    # pingouin calls pandas APIs that pandas deprecates; the numbers are unaffected
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def grades_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The grade rows as a DataFrame with the columns the functions here read."""
    cols = ["reader", "case", "method", "showing", "imported", "grade", "fit_for_use"]
    df = pd.DataFrame(rows) if rows else pd.DataFrame(columns=cols)
    for c in cols:
        if c not in df:
            df[c] = None
    df["grade"] = df["grade"].astype(float)
    df["imported"] = df["imported"].fillna(False).astype(bool)
    return df


def _blinded_first(df: pd.DataFrame) -> pd.DataFrame:
    return df[(~df["imported"]) & (df["showing"] == "first")]


def _case_means(df: pd.DataFrame) -> pd.DataFrame:
    """(case x method) mean grade over readers, first showings."""
    return _blinded_first(df).pivot_table(index="case", columns="method", values="grade",
                                          aggfunc="mean")


def method_summary(df: pd.DataFrame, *, confidence: float = 0.95) -> pd.DataFrame:
    """Per method: cases, grades, mean grade and its t interval, fit-for-use rate (Wilson).

    The mean grade is the mean over cases of each case's mean over its readers; its
    interval is Student's t over those case means (NaN with fewer than 2 cases).
    """
    from statsmodels.stats.proportion import proportion_confint

    first = _blinded_first(df)
    means = _case_means(df)
    out = []
    for method in sorted(first["method"].unique()):
        x = means[method].dropna().to_numpy(float) if method in means else np.array([])
        mean = float(np.mean(x)) if len(x) else math.nan
        lo = hi = math.nan
        if len(x) >= 2:
            sem = sps.sem(x)
            lo, hi = (mean, mean) if sem == 0 else sps.t.interval(
                confidence, len(x) - 1, loc=mean, scale=sem)
        fit = first.loc[first["method"] == method, "fit_for_use"].dropna().astype(bool)
        k, n = int(fit.sum()), len(fit)
        f_lo, f_hi = (proportion_confint(k, n, alpha=1 - confidence, method="wilson")
                      if n else (math.nan, math.nan))
        out.append({"method": method, "cases": len(x),
                    "grades": int((first["method"] == method).sum()),
                    "mean_grade": mean, "ci_low": float(lo), "ci_high": float(hi),
                    "fit_for_use": k, "answered": n, "fit_rate": k / n if n else math.nan,
                    "fit_ci_low": float(f_lo), "fit_ci_high": float(f_hi)})
    return pd.DataFrame(out)


def pairwise_tests(df: pd.DataFrame) -> pd.DataFrame:
    """Each pair of methods: paired cases, mean difference, Wilcoxon p, Holm-adjusted p."""
    from statsmodels.stats.multitest import multipletests

    means = _case_means(df)
    rows = []
    for a, b in itertools.combinations(sorted(means.columns), 2):
        pair = means[[a, b]].dropna()
        d = (pair[a] - pair[b]).to_numpy(float)
        p = stat = math.nan
        if len(d) and np.any(d != 0):
            res = sps.wilcoxon(pair[a], pair[b])
            stat, p = float(res.statistic), float(res.pvalue)
        elif len(d):
            p = 1.0  # every case graded the same for both
        rows.append({"method_a": a, "method_b": b, "cases": len(d),
                     "mean_difference": float(d.mean()) if len(d) else math.nan,
                     "wilcoxon_w": stat, "p": p})
    table = pd.DataFrame(rows, columns=["method_a", "method_b", "cases", "mean_difference",
                                        "wilcoxon_w", "p", "p_holm"])
    ok = table["p"].notna()
    if ok.any():
        table.loc[ok, "p_holm"] = multipletests(table.loc[ok, "p"], method="holm")[1]
    return table


def weighted_kappa(a, b, *, weights: str = "quadratic") -> dict[str, float]:
    """Cohen's kappa of two gradings of the same items, weighted over the grade steps.

    Parameters
    ----------
    a, b : array-like of float
        Grades 0..5 in steps of 0.5, item by item.
    weights : {"quadratic", "linear", "none"}

    Returns
    -------
    dict
        ``kappa``, ``ci_low``, ``ci_high`` (95 %, statsmodels' asymptotic standard error),
        ``n`` items.
    """
    from statsmodels.stats.inter_rater import cohens_kappa

    ia = np.rint(np.asarray(a, float) * 2).astype(int)
    ib = np.rint(np.asarray(b, float) * 2).astype(int)
    table = np.zeros((len(GRADE_LEVELS), len(GRADE_LEVELS)))
    np.add.at(table, (ia, ib), 1)
    with _quiet():  # a degenerate table (variance ~ -1e-14) has no interval: NaN
        res = cohens_kappa(table, wt=None if weights == "none" else weights)
    return {"kappa": float(res.kappa), "ci_low": float(res.kappa_low),
            "ci_high": float(res.kappa_upp), "n": len(ia)}


def icc(long: pd.DataFrame, *, targets: str, raters: str, ratings: str) -> dict[str, float]:
    """ICC(A,1) and ICC(A,k) (two-way random, absolute agreement) by pingouin.

    Only targets rated by every rater count; fewer than 5 give NaN (``n`` says how many).
    """
    import pingouin

    wide = long.pivot_table(index=targets, columns=raters, values=ratings, aggfunc="mean")
    wide = wide.dropna()
    nan = {"icc": math.nan, "ci_low": math.nan, "ci_high": math.nan, "icc_k": math.nan,
           "n": len(wide), "raters": wide.shape[1]}
    if len(wide) < _MIN_ICC_ITEMS or wide.shape[1] < 2 or np.ptp(wide.to_numpy()) == 0:
        return nan
    data = wide.reset_index().melt(id_vars=targets, var_name=raters, value_name=ratings)
    data[targets] = data[targets].astype(str)
    with _quiet():
        table = pingouin.intraclass_corr(data=data, targets=targets, raters=raters,
                                         ratings=ratings)
    single, average = table.iloc[1], table.iloc[4]  # ICC2 / ICC(A,1), ICC2k / ICC(A,k)
    lo, hi = single["CI95"] if "CI95" in single else single["CI95%"]
    return {"icc": float(single["ICC"]), "ci_low": float(lo), "ci_high": float(hi),
            "icc_k": float(average["ICC"]), "n": len(wide), "raters": wide.shape[1]}


def inter_reader(df: pd.DataFrame) -> dict[str, Any]:
    """Agreement between readers on the first showings (see the module docstring)."""
    first = _blinded_first(df).copy()
    first["item"] = first["case"].astype(str) + " | " + first["method"].astype(str)
    readers = sorted(first["reader"].unique())
    out: dict[str, Any] = {"readers": readers, "kappa": None}
    if len(readers) < 2:
        out["icc"] = None
        return out
    out["icc"] = icc(first, targets="item", raters="reader", ratings="grade")
    if len(readers) == 2:
        wide = first.pivot_table(index="item", columns="reader", values="grade").dropna()
        if len(wide):
            out["kappa"] = {w: weighted_kappa(wide[readers[0]], wide[readers[1]], weights=w)
                            for w in ("quadratic", "linear")}
    out["fit_for_use_fleiss"] = _fleiss_fit(first, readers)
    return out


def _fleiss_fit(first: pd.DataFrame, readers: list[str]) -> dict[str, float] | None:
    from statsmodels.stats.inter_rater import aggregate_raters, fleiss_kappa

    fit = first.dropna(subset=["fit_for_use"])
    wide = fit.pivot_table(index="item", columns="reader", values="fit_for_use",
                           aggfunc="first").dropna()
    if len(wide) < 2 or wide.shape[1] < 2:
        return None
    counts, _cats = aggregate_raters(wide.to_numpy(int))
    if counts.shape[1] < 2:
        return {"kappa": math.nan, "n": len(wide)}  # every answer the same: undefined
    with _quiet():
        return {"kappa": float(fleiss_kappa(counts)), "n": len(wide)}


def intra_reader(df: pd.DataFrame) -> dict[str, Any]:
    """Agreement of each reader with themselves on the repeated showings."""
    blind = df[~df["imported"]]
    pivot = blind.pivot_table(index=["reader", "case", "method"], columns="showing",
                              values="grade", aggfunc="mean")
    if "repeat" not in pivot or "first" not in pivot:
        return {"per_reader": [], "icc": None}
    pairs = pivot[["first", "repeat"]].dropna().reset_index()
    per_reader = []
    for reader, g in pairs.groupby("reader"):
        k = weighted_kappa(g["first"], g["repeat"]) if len(g) >= 2 else None
        per_reader.append({"reader": reader, "pairs": len(g),
                           "kappa": None if k is None else k["kappa"],
                           "mean_abs_difference": float((g["first"] - g["repeat"]).abs()
                                                        .mean())})
    pairs["item"] = (pairs["reader"].astype(str) + " | " + pairs["case"].astype(str)
                     + " | " + pairs["method"].astype(str))
    long = pairs.melt(id_vars="item", value_vars=["first", "repeat"], var_name="showing",
                      value_name="grade")
    return {"per_reader": per_reader,
            "icc": icc(long, targets="item", raters="showing", ratings="grade")}
