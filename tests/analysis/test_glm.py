"""Tests of analysis.glm: repeated-measures ANOVA, contrasts and post hoc (sec. 3.2.1-3.2.2)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from statsmodels.stats.anova import AnovaRM

from impep.analysis.glm import (
    ANOVA_COLUMNS,
    cell_means,
    posthoc_pairwise,
    rm_anova,
    within_contrast,
)
from impep.models.errors import DataError


def _design(n_subjects=10, levels=("left", "right", "up"), effects=(0.0, 8.0, -6.0),
            second=None, reps=2, seed=0, noise=4.0, correlated=False):
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_subjects):
        offset = rng.normal(0, 5)
        slope = rng.normal(0, 4) if correlated else 0.0
        for li, (level, effect) in enumerate(zip(levels, effects, strict=True)):
            for b_level, b_effect in (second or {None: 0.0}).items():
                for _ in range(reps):
                    row = {"subject": f"s{s:02d}", "direction": level,
                           "y": 50 + offset + effect + b_effect + slope * li
                           + rng.normal(0, noise)}
                    if b_level is not None:
                        row["angle"] = b_level
                    rows.append(row)
    return pd.DataFrame(rows)


def _hand_one_way(wide: np.ndarray):
    """F, p, Greenhouse-Geisser epsilon and Mauchly's W of a subjects x levels table."""
    n, k = wide.shape
    grand = wide.mean()
    ss_a = n * np.sum((wide.mean(axis=0) - grand) ** 2)
    ss_s = k * np.sum((wide.mean(axis=1) - grand) ** 2)
    ss_err = np.sum((wide - grand) ** 2) - ss_a - ss_s
    df1, df2 = k - 1, (k - 1) * (n - 1)
    f = (ss_a / df1) / (ss_err / df2)
    cov = np.cov(wide, rowvar=False)
    centre = np.eye(k) - 1.0 / k
    dc = centre @ cov @ centre
    eps = np.trace(dc) ** 2 / ((k - 1) * np.sum(dc ** 2))
    # orthonormal contrasts (Helmert), then Mauchly's W
    helmert = np.linalg.qr(np.vstack([np.ones(k), np.eye(k)[:-1]]).T)[0][:, 1:]
    m = helmert.T @ cov @ helmert
    w = np.linalg.det(m) / (np.trace(m) / (k - 1)) ** (k - 1)
    return f, stats.f.sf(f, df1, df2), eps, w, ss_a / (ss_a + ss_err), stats.f.sf(
        f, eps * df1, eps * df2)


def test_one_way_matches_hand_computation():
    df = _design(correlated=True, seed=3)
    table = rm_anova(df, "y", "direction", "subject")
    assert list(table.columns) == list(ANOVA_COLUMNS)
    wide = df.groupby(["subject", "direction"])["y"].mean().unstack().to_numpy()
    f, p, eps, w, np2, p_gg = _hand_one_way(wide)
    row = table.iloc[0]
    assert row["Source"] == "direction"
    assert (row["ddof1"], row["ddof2"], row["n_subjects"]) == (2, 18, 10)
    assert row["F"] == pytest.approx(f, rel=1e-9)
    assert row["p_unc"] == pytest.approx(p, rel=1e-9)
    assert row["eps"] == pytest.approx(eps, rel=1e-6)
    assert row["W_spher"] == pytest.approx(w, rel=1e-6)
    assert row["np2"] == pytest.approx(np2, rel=1e-9)
    assert row["p_GG_corr"] == pytest.approx(p_gg, rel=1e-6)
    assert row["p_GG_corr"] >= row["p_unc"]
    assert 0.5 <= row["eps"] <= 1.0  # lower bound 1 / (k - 1)


def test_two_way_uncorrected_f_matches_statsmodels():
    df = _design(second={"23": 0.0, "45": -5.0}, seed=1)
    ours = rm_anova(df, "y", ["direction", "angle"], "subject").set_index("Source")
    ref = AnovaRM(df, "y", "subject", within=["direction", "angle"],
                  aggregate_func="mean").fit().anova_table
    for source in ("direction", "angle", "direction:angle"):
        name = source.replace(":", " * ")
        assert ours.loc[name, "F"] == pytest.approx(ref.loc[source, "F Value"], rel=1e-9)
        assert ours.loc[name, "ddof1"] == ref.loc[source, "Num DF"]
        assert ours.loc[name, "ddof2"] == ref.loc[source, "Den DF"]
        assert ours.loc[name, "p_unc"] == pytest.approx(ref.loc[source, "Pr > F"], rel=1e-7)
    # a two-level factor always satisfies sphericity: eps = W = 1, corrected p = uncorrected
    assert ours.loc["angle", "eps"] == 1.0 and ours.loc["angle", "W_spher"] == 1.0
    assert ours.loc["angle", "p_GG_corr"] == ours.loc["angle", "p_unc"]


def test_no_effect_is_not_significant_and_effect_is():
    null = rm_anova(_design(effects=(0, 0, 0), seed=5), "y", "direction", "subject")
    strong = rm_anova(_design(effects=(0, 15, -15), seed=5), "y", "direction", "subject")
    assert null.loc[0, "p_unc"] > 0.05
    assert strong.loc[0, "p_unc"] < 1e-6


def test_incomplete_subject_is_dropped_and_missing_column_named():
    df = _design()
    df = df[~((df["subject"] == "s03") & (df["direction"] == "up"))]
    assert rm_anova(df, "y", "direction", "subject").loc[0, "n_subjects"] == 9
    assert set(cell_means(df, "y", "direction", "subject")["subject"]) == {
        f"s{s:02d}" for s in range(10) if s != 3}
    with pytest.raises(DataError, match="percent"):
        rm_anova(df, "percent", "direction", "subject")
    with pytest.raises(DataError, match="one or two"):
        rm_anova(df, "y", ["a", "b", "c"], "subject")
    with pytest.raises(DataError, match=">= 2 levels"):
        rm_anova(df[df["direction"] == "up"], "y", "direction", "subject")


def test_within_contrast_is_paired_t_squared():
    df = _design(seed=7)
    result = within_contrast(df, "y", "direction", "right", "left", "subject")
    wide = df.groupby(["subject", "direction"])["y"].mean().unstack()
    t = stats.ttest_rel(wide["right"], wide["left"])
    assert (result["ddof1"], result["ddof2"]) == (1, 9)
    assert result["F"] == pytest.approx(t.statistic ** 2, rel=1e-12)
    assert result["p_unc"] == pytest.approx(t.pvalue, rel=1e-12)
    assert result["mean_difference"] == pytest.approx((wide["right"] - wide["left"]).mean())
    assert result["contrast"] == "right vs left"


def test_horizontal_vs_vertical_contrast_pools_levels():
    df = _design(levels=("left", "right", "up", "down"), effects=(5, 9, -4, -6), seed=2)
    result = within_contrast(df, "y", "direction", ("left", "right"), ("up", "down"),
                             "subject")
    wide = df.groupby(["subject", "direction"])["y"].mean().unstack()
    score = wide[["left", "right"]].mean(axis=1) - wide[["up", "down"]].mean(axis=1)
    t = stats.ttest_1samp(score, 0.0)
    assert result["F"] == pytest.approx(t.statistic ** 2)
    assert result["mean_difference"] == pytest.approx(score.mean())
    assert result["p_unc"] < 0.001
    with pytest.raises(DataError, match="overlap"):
        within_contrast(df, "y", "direction", ("left", "up"), ("up",), "subject")
    with pytest.raises(DataError, match="sideways"):
        within_contrast(df, "y", "direction", "sideways", "up", "subject")


@settings(max_examples=25)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 15))
def test_two_level_contrast_equals_anova_f(seed, n):
    df = _design(n_subjects=n, levels=("left", "right"), effects=(0.0, 2.0), seed=seed)
    contrast = within_contrast(df, "y", "direction", "right", "left", "subject")
    anova = rm_anova(df, "y", "direction", "subject").iloc[0]
    assert contrast["F"] == pytest.approx(anova["F"], rel=1e-8)
    assert contrast["p_unc"] == pytest.approx(anova["p_unc"], rel=1e-6)
    assert contrast["np2"] == pytest.approx(anova["np2"], rel=1e-8)


def test_posthoc_is_bonferroni_corrected_paired_t():
    df = _design(levels=("left", "right", "up", "down"), effects=(0, 10, -8, -9), seed=4)
    table = posthoc_pairwise(df, "y", "direction", "subject")
    assert len(table) == 6
    wide = df.groupby(["subject", "direction"])["y"].mean().unstack()
    for _, row in table.iterrows():
        t = stats.ttest_rel(wide[row["A"]], wide[row["B"]])
        assert row["p_unc"] == pytest.approx(t.pvalue, rel=1e-6)
        assert row["p_corr"] == pytest.approx(min(1.0, 6 * t.pvalue), rel=1e-6)
        assert row["mean_difference"] == pytest.approx((wide[row["A"]] - wide[row["B"]]).mean())


def test_fewer_subjects_than_levels_reports_f_without_sphericity():
    # Mauchly's test is undefined with n - 1 < k - 1 (pingouin divides by zero); F is not.
    rng = np.random.default_rng(0)
    rows = [dict(s=s, c=c, y=float(rng.normal()) + (c == "b")) for s in range(2) for c in "abc"]
    table = rm_anova(pd.DataFrame(rows), "y", "c", "s")
    assert table.loc[0, "ddof1"] == 2 and table.loc[0, "ddof2"] == 2
    assert np.isfinite(table.loc[0, "F"]) and np.isfinite(table.loc[0, "p_unc"])
    assert np.isnan(table.loc[0, "eps"]) and np.isnan(table.loc[0, "p_spher"])


def _random_design(n_subjects, levels_a, levels_b=None, seed=0):
    rng = np.random.default_rng(seed)
    rows = [dict(s=s, a=a, b=b, y=float(rng.normal()) + a)
            for s in range(n_subjects) for a in range(levels_a)
            for b in range(levels_b or 1)]
    return pd.DataFrame(rows), (["a", "b"] if levels_b else "a")


def _undefined(row) -> bool:
    return (all(np.isnan(row[c]) for c in ("eps", "p_GG_corr", "W_spher", "p_spher"))
            and row["sphericity"] is pd.NA and np.isfinite(row["F"])
            and np.isfinite(row["p_unc"]))


@pytest.mark.parametrize("n_subjects", [2, 3])
def test_sphericity_is_undefined_with_fewer_subjects_than_the_effect_needs(n_subjects):
    """With k = 4 levels (df1 = 3) and n - 1 < 3, pingouin runs and reports
    W = 0 or 4.9e-33 with p = 0 or 1, eps = 1 / (k - 1) and a 'corrected' p; these are not
    estimates: NaN / NA."""
    df, within = _random_design(n_subjects, 4)
    row = rm_anova(df, "y", within, "s").iloc[0]
    assert row["ddof1"] == 3 and row["n_subjects"] == n_subjects
    assert _undefined(row), row


def test_two_way_interaction_with_too_few_subjects_has_no_sphericity():
    """3 x 3 with n = 3: the main effects (df1 = 2 = n - 1) have Mauchly's test, the
    interaction (df1 = 4 > n - 1) does not (pingouin gave W = 0, p = 0)."""
    df, within = _random_design(3, 3, 3, seed=1)
    table = rm_anova(df, "y", within, "s").set_index("Source")
    assert _undefined(table.loc["a * b"])
    for effect in ("a", "b"):
        row = table.loc[effect]
        assert 0.5 <= row["eps"] <= 1.0 and 0 < row["W_spher"] <= 1 and 0 <= row["p_spher"] <= 1
        assert row["p_GG_corr"] >= row["p_unc"] and row["sphericity"] in (True, False)


def test_one_degree_of_freedom_effects_have_sphericity_and_others_are_not_filled():
    # 2 x 3 with n = 2: the two-level factor (df1 = 1) has eps = W = 1; the three-level factor
    # and the interaction (df1 = 2 > n - 1 = 1) have nothing
    df, within = _random_design(2, 2, 3, seed=2)
    table = rm_anova(df, "y", within, "s").set_index("Source")
    row = table.loc["a"]
    assert (row["eps"], row["W_spher"], row["p_spher"]) == (1.0, 1.0, 1.0)
    assert bool(row["sphericity"])  # True, not NA (bool(NA) raises)
    assert row["p_GG_corr"] == row["p_unc"]
    assert _undefined(table.loc["b"]) and _undefined(table.loc["a * b"])
