"""Repeated-measures GLMs of the thesis's psychophysics (sec. 3.2.1-3.2.2).

The thesis analysed every experiment with SPSS 16's "GLM repeated measures": omnibus F tests of
within-subject factors (grating angle, global motion direction, visual or auditory context),
Greenhouse-Geisser corrected when Mauchly's test rejects sphericity, within-subject contrasts
reported as ``F(1, n - 1)`` (right vs left, horizontal vs vertical; sec. 3.2.1) and
Bonferroni-corrected post hoc pairwise comparisons (Exp. 3; the context experiments of
sec. 3.2.2). This module gives the same three things on tidy pandas tables:

* :func:`rm_anova` -- one or two within-subject factors, through :func:`pingouin.rm_anova`
  (statsmodels' ``AnovaRM`` gives the same uncorrected F but no sphericity correction);
* :func:`within_contrast` -- the ``F(1, n - 1)`` test of one set of levels against another;
* :func:`posthoc_pairwise` -- paired t tests of every pair of levels, Bonferroni corrected.

Every function first averages repeated trials to one value per subject and cell (SPSS's
repeated-measures layout: one row per subject, one column per cell) and drops subjects with an
empty cell (listwise deletion, as SPSS does), reporting how many were kept.

Examples
--------
>>> import numpy as np, pandas as pd
>>> rng = np.random.default_rng(0)
>>> df = pd.DataFrame([{"subject": s, "direction": d, "coherent": 50 + 10 * (d == "right")
...                     + rng.normal(0, 3)} for s in range(8) for d in ("left", "right", "up")])
>>> table = rm_anova(df, "coherent", "direction", "subject")
>>> row = table.loc[0]
>>> row["Source"], int(row["ddof1"]), int(row["ddof2"])
('direction', 2, 14)
>>> bool(table.loc[0, "p_unc"] < 0.001)
True
>>> c = within_contrast(df, "coherent", "direction", "right", "left", "subject")
>>> (c["ddof1"], c["ddof2"], bool(c["F"] > 20))
(1, 7, True)
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
import pingouin as pg
from scipy import stats

from impep.models.errors import DataError

__all__ = [
    "ANOVA_COLUMNS",
    "cell_means",
    "posthoc_pairwise",
    "rm_anova",
    "within_contrast",
]

#: Columns of :func:`rm_anova`'s table, in order (pingouin's names).
ANOVA_COLUMNS = ("Source", "F", "ddof1", "ddof2", "p_unc", "p_GG_corr", "eps", "np2",
                 "sphericity", "W_spher", "p_spher", "n_subjects")


def _as_list(within: str | Sequence[str]) -> list[str]:
    return [within] if isinstance(within, str) else list(within)


def cell_means(df: pd.DataFrame, dv: str, within: str | Sequence[str],
               subject: str) -> pd.DataFrame:
    """One mean of ``dv`` per subject and within-subject cell, complete subjects only.

    Parameters
    ----------
    df : DataFrame
        Tidy table, one row per trial (or already one per cell).
    dv : str
        Dependent variable column (e.g. percent coherent time).
    within : str or sequence of str
        Within-subject factor column(s).
    subject : str
        Subject identifier column.

    Returns
    -------
    DataFrame
        Columns ``subject``, the factors and ``dv``; rows with a NaN ``dv`` are ignored before
        averaging, and subjects missing any cell of the full factorial design are dropped.

    Raises
    ------
    DataError
        If a column is missing, or fewer than two subjects or two levels remain.
    """
    factors = _as_list(within)
    missing = [c for c in (dv, subject, *factors) if c not in df.columns]
    if missing:
        raise DataError(f"columns {missing} not in the table; it has {list(df.columns)}")
    data = df[[subject, *factors, dv]].copy()
    data[dv] = pd.to_numeric(data[dv], errors="coerce")
    data = data.dropna(subset=[dv])
    means = data.groupby([subject, *factors], observed=True, sort=True)[dv].mean().reset_index()
    n_cells = int(np.prod([means[f].nunique() for f in factors])) if len(means) else 0
    counts = means.groupby(subject, observed=True)[dv].count()
    complete = counts.index[counts == n_cells]
    means = means[means[subject].isin(complete)].reset_index(drop=True)
    for factor in factors:
        if means[factor].nunique() < 2:
            raise DataError(f"within-subject factor {factor!r} needs >= 2 levels with data, got "
                            f"{sorted(means[factor].unique().tolist())}")
    if means[subject].nunique() < 2:
        raise DataError(f"a repeated-measures test needs >= 2 subjects with every cell of "
                        f"{factors}, got {means[subject].nunique()}")
    return means


def _anova_without_sphericity(means: pd.DataFrame, dv: str, factors: list[str],
                              subject: str) -> pd.DataFrame:
    from statsmodels.stats.anova import AnovaRM

    fit = AnovaRM(means, depvar=dv, subject=subject, within=factors).fit().anova_table
    df1 = fit["Num DF"].to_numpy(float)
    df2 = fit["Den DF"].to_numpy(float)
    f = fit["F Value"].to_numpy(float)
    return pd.DataFrame({
        "Source": [" * ".join(name.split(":")) for name in fit.index],
        "F": f, "DF": df1, "ddof2": df2, "p_unc": fit["Pr > F"].to_numpy(float),
        # partial eta squared from F: SS_eff / (SS_eff + SS_err) = F df1 / (F df1 + df2)
        "np2": f * df1 / (f * df1 + df2),
    })


def rm_anova(df: pd.DataFrame, dv: str, within: str | Sequence[str], subject: str,
             ) -> pd.DataFrame:
    """Repeated-measures ANOVA with Mauchly's test and the Greenhouse-Geisser correction.

    The thesis's "GLM repeated measures" (SPSS 16; sec. 3.2.1 main effects of grating angle and
    of global motion direction; sec. 3.2.2 main effects of visual and auditory context).

    Parameters
    ----------
    df : DataFrame
        Tidy table with one row per trial or per subject and cell.
    dv : str
        Dependent variable (e.g. ``percent_coherent``, ``direction_index``).
    within : str or sequence of one or two str
        Within-subject factors.
    subject : str
        Subject identifier column.

    Returns
    -------
    DataFrame
        One row per effect (each factor, and their interaction for two factors) with columns
        :data:`ANOVA_COLUMNS`: ``F``; ``ddof1``, ``ddof2`` (uncorrected degrees of freedom);
        ``p_unc``; ``p_GG_corr`` (the p value at ``eps * ddof1``, ``eps * ddof2``); ``eps``
        (Greenhouse-Geisser epsilon); ``np2`` (partial eta squared,
        ``SS_effect / (SS_effect + SS_error)``); ``sphericity`` (nullable boolean), ``W_spher``,
        ``p_spher`` (Mauchly's test); ``n_subjects`` (complete subjects used). For an effect
        with one degree of freedom (``ddof1 = 1``: a two-level factor, or the interaction of
        two) sphericity always holds: ``eps = W = p_spher = 1``, ``sphericity`` True and
        ``p_GG_corr = p_unc``. When ``n_subjects - 1 < ddof1`` (too few subjects for the
        effect's ``ddof1 = prod(levels - 1)`` contrasts) Mauchly's test and eps are undefined:
        ``eps``, ``p_GG_corr``, ``W_spher``, ``p_spher`` are NaN and ``sphericity`` NA; the
        uncorrected F test is still valid.

    Raises
    ------
    DataError
        If columns are missing, more than two factors are given, or too few subjects/levels.

    References
    ----------
    Thesis sec. 3.2.1-3.2.2. Greenhouse & Geisser (1959); Mauchly (1940).
    """
    factors = _as_list(within)
    if not 1 <= len(factors) <= 2:
        raise DataError(f"within must name one or two factors, got {factors}")
    means = cell_means(df, dv, factors, subject)
    with warnings.catch_warnings():  # pingouin 0.7 uses pandas' deprecated inplace= keyword
        warnings.simplefilter("ignore", DeprecationWarning)
        arguments = dict(data=means, dv=dv, within=factors if len(factors) > 1 else factors[0],
                         subject=subject, detailed=False, effsize="np2")
        try:
            table = pg.rm_anova(correction=True, **arguments)
            mauchly_defined = True
        except ZeroDivisionError:
            # Mauchly's test needs n - 1 >= k - 1 residual degrees of freedom; with fewer
            # subjects than levels it is undefined and pingouin (which always runs it) divides
            # by zero. The F test is still valid: take it from statsmodels' AnovaRM and report
            # eps, p_GG_corr and the sphericity columns as NaN.
            table = _anova_without_sphericity(means, dv, factors, subject)
            mauchly_defined = False
    table = table.rename(columns={"DF": "ddof1"})
    n_subjects = int(means[subject].nunique())
    out = pd.DataFrame({"Source": table["Source"].astype(str)})
    out["F"] = table["F"].astype(float)
    out["ddof1"] = table["ddof1"].astype(int)
    out["ddof2"] = table["ddof2"].astype(int)
    out["p_unc"] = table["p_unc"].astype(float)
    out["np2"] = table["np2"].astype(float)

    def column(name: str) -> pd.Series:
        return (table[name].astype(float) if name in table
                else pd.Series(np.nan, index=table.index))

    out["eps"] = column("eps")
    out["p_GG_corr"] = column("p_GG_corr")
    out["W_spher"] = column("W_spher")
    out["p_spher"] = column("p_spher")
    sphericity = (table["sphericity"] if "sphericity" in table
                  else pd.Series(pd.NA, index=table.index))
    out["sphericity"] = pd.array([None if pd.isna(v) else bool(v) for v in sphericity],
                                 dtype="boolean")
    # Per effect, with df1 = prod(levels - 1) its within-subject degrees of freedom:
    # * df1 = 1 (a two-level factor, or the interaction of two): sphericity holds trivially,
    #   eps = W = p_spher = 1 and the corrected p is the uncorrected one (pingouin leaves some
    #   of these empty);
    # * n - 1 < df1: the sample covariance of the df1 contrasts is singular, so Mauchly's W
    #   (pingouin gives 0 or 4.9e-33, and p 0 or 1) and the Greenhouse-Geisser eps are not
    #   estimates of anything: NaN / NA, whatever pingouin returned;
    # * otherwise pingouin's values, NaN left as NaN.
    one_df = (out["ddof1"] == 1).to_numpy()
    undefined = (n_subjects - 1 < out["ddof1"]).to_numpy() | (not mauchly_defined)
    undefined &= ~one_df
    out.loc[one_df, ["eps", "W_spher", "p_spher"]] = 1.0
    out.loc[one_df, "p_GG_corr"] = out.loc[one_df, "p_unc"]
    out.loc[one_df, "sphericity"] = True
    out.loc[undefined, ["eps", "p_GG_corr", "W_spher", "p_spher"]] = np.nan
    out.loc[undefined, "sphericity"] = pd.NA
    out["n_subjects"] = n_subjects
    return out[list(ANOVA_COLUMNS)].reset_index(drop=True)


def _levels(value) -> list:
    if isinstance(value, str) or not isinstance(value, Sequence):
        return [value]
    return list(value)


def within_contrast(df: pd.DataFrame, dv: str, factor: str, a, b, subject: str) -> dict:
    """The ``F(1, n - 1)`` within-subject contrast of level(s) ``a`` against level(s) ``b``.

    Each subject's contrast score is the mean of its cell means over the levels in ``a`` minus
    the mean over the levels in ``b`` (other factors in ``df`` are averaged over first); the
    test is the one-sample test of those scores against 0, ``F = t^2`` with 1 and ``n - 1``
    degrees of freedom -- what SPSS reports as a within-subjects contrast (sec. 3.2.1: right vs
    left ``F = 5.537, P = .04``; horizontal (left, right) vs vertical (up, down)).

    Parameters
    ----------
    df : DataFrame
        Tidy table.
    dv, factor, subject : str
        Dependent variable, within-subject factor and subject columns.
    a, b : level or sequence of levels
        The two sides of the contrast, e.g. ``"right"`` vs ``"left"`` or
        ``("left", "right")`` vs ``("up", "down")``.

    Returns
    -------
    dict
        ``contrast`` (a label), ``F``, ``ddof1`` (1), ``ddof2`` (n - 1), ``p_unc``,
        ``mean_difference`` (mean of ``a`` minus mean of ``b``, in ``dv`` units), ``np2``
        (``F / (F + ddof2)``), ``n_subjects``.

    Raises
    ------
    DataError
        If a level is absent, the two sides overlap, or fewer than two subjects have data.
    """
    side_a, side_b = _levels(a), _levels(b)
    if set(side_a) & set(side_b):
        raise DataError(f"contrast sides overlap: {side_a} vs {side_b}")
    if factor not in df.columns:
        raise DataError(f"factor column {factor!r} not in the table; it has {list(df.columns)}")
    present = set(df[factor].dropna().unique().tolist())
    absent = [v for v in (*side_a, *side_b) if v not in present]
    if absent:
        raise DataError(f"levels {absent} of {factor!r} have no rows; present: "
                        f"{sorted(map(str, present))}")
    used = df[df[factor].isin([*side_a, *side_b])]
    means = cell_means(used, dv, factor, subject)
    wide = means.pivot(index=subject, columns=factor, values=dv)
    scores = wide[side_a].mean(axis=1) - wide[side_b].mean(axis=1)
    n = int(scores.size)
    result = stats.ttest_1samp(scores.to_numpy(float), 0.0)
    t = float(result.statistic)
    f_value = t * t if np.isfinite(t) else np.nan
    label = f"{'+'.join(map(str, side_a))} vs {'+'.join(map(str, side_b))}"
    return {
        "contrast": label,
        "F": f_value,
        "ddof1": 1,
        "ddof2": n - 1,
        "p_unc": float(result.pvalue),
        "mean_difference": float(scores.mean()),
        "np2": f_value / (f_value + n - 1) if np.isfinite(f_value) else np.nan,
        "n_subjects": n,
    }


def posthoc_pairwise(df: pd.DataFrame, dv: str, factor: str, subject: str, *,
                     padjust: str = "bonf") -> pd.DataFrame:
    """Paired t tests between every pair of levels of ``factor``, Bonferroni-corrected.

    The thesis's *post hoc* analyses (Exp. 3 of sec. 3.2.1: up vs right, up vs left, ...;
    sec. 3.2.2: congruent vs incongruent visual context). Other factors are averaged over.

    Parameters
    ----------
    df : DataFrame
        Tidy table.
    dv, factor, subject : str
        Dependent variable, within-subject factor and subject columns.
    padjust : str
        pingouin's correction name; ``"bonf"`` (default) multiplies each p by the number of
        pairs (capped at 1), ``"holm"``, ``"fdr_bh"`` or ``"none"`` are also accepted.

    Returns
    -------
    DataFrame
        Columns ``A``, ``B`` (the levels), ``T``, ``dof``, ``p_unc``, ``p_corr``,
        ``mean_difference`` (A minus B), ``hedges``, ``n_subjects``.
    """
    means = cell_means(df, dv, factor, subject)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        table = pg.pairwise_tests(data=means, dv=dv, within=factor, subject=subject,
                                  padjust=padjust, effsize="hedges")
    wide = means.pivot(index=subject, columns=factor, values=dv)
    out = table[["A", "B", "T", "dof", "p_unc"]].copy()
    out["p_corr"] = table["p_corr"].astype(float) if "p_corr" in table else out["p_unc"]
    out["mean_difference"] = [float((wide[x] - wide[y]).mean())
                              for x, y in zip(out["A"], out["B"], strict=True)]
    out["hedges"] = table["hedges"].astype(float)
    out["n_subjects"] = int(wide.shape[0])
    return out.reset_index(drop=True)
