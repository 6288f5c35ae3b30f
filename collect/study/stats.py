"""Study statistics from the logs: every number is computed from the session manifests and the
episode MCAP files (their outcome metadata), so it can be traced to an episode and its segments.

Tables (the paper's layouts):
- Table II: per task and condition, success rate and execution time mean +- std over successful
  episodes, and the difference between the conditions;
- Table III: the same per end effector, when the sessions used more than one;
- workload: Likert means +- std per item and condition; practice time per modality;
- paired tests across operators (Wilcoxon signed-rank on per-operator values, with n and p) where
  at least ``min_pairs`` operators have both conditions.
Standard deviations are sample standard deviations (ddof = 1); with one value they are undefined
and shown as "-".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from collect.episode.questionnaire import ITEM_KEYS, ITEMS

CONDITIONS = ("preview", "no-preview")


def load_sessions(sessions: list[Path]) -> list:
    from collect.episode.manager import Session

    return [Session.load(s) for s in Session.folders(sessions)]


def episode_table(sessions) -> tuple[pd.DataFrame, list[str]]:
    """One row per kept episode (discarded takes left out and listed in the notes); unreadable
    files are named in the notes and counted as such, never silently dropped."""
    from collect.episode.reader import EpisodeFileError, read_episode

    rows, notes = [], []
    for s in sessions:
        m = s.manifest
        ee_kind = m.get("rig", {}).get("end_effector", {}).get("kind", "")
        for e in m["episodes"]:
            if e.get("status") == "discarded":
                notes.append(f"{s.name}/{e['file']}: discarded take, not counted")
                continue
            path = s.root / e["file"]
            row = {
                "session": s.name,
                "operator": m["operator"],
                "condition": m["condition"],
                "task": e["task"],
                "end_effector": ee_kind,
                "episode": e["index"],
                "file": str(path),
            }
            try:
                ep = read_episode(path)
                o = ep.outcome
                row.update(
                    outcome=o.get("outcome", ""),
                    wall_time_s=float(o.get("wall_time_s", np.nan)),
                    included_time_s=float(o.get("included_time_s", np.nan)),
                    # the physics sim rig's own verdict, beside the operator's mark (None: no predicate)
                    sim_success=o.get("sim_success"),
                )
                ee_kind_file = ep.metadata.get("rig", {}).get("end_effector", {}).get("kind")
                if ee_kind_file:
                    row["end_effector"] = ee_kind_file
            except EpisodeFileError as exc:
                notes.append(f"{path}: unreadable ({exc}); not counted. Try: collect recover {path}")
                continue
            if row["outcome"] == "aborted" and o.get("policy", {}).get("fault"):
                row["outcome"] = "failure"  # the policy's own fault (NaN, far-away actions) is its failure
                notes.append(f"{path}: aborted ({o.get('reason')}); counted as the policy's failure")
            if row["outcome"] not in ("success", "failure"):
                notes.append(f"{path}: outcome {row['outcome'] or 'missing'}; not counted")
                continue
            row["success"] = row["outcome"] == "success"
            rows.append(row)
    cols = [
        "session",
        "operator",
        "condition",
        "task",
        "end_effector",
        "episode",
        "file",
        "outcome",
        "success",
        "wall_time_s",
        "included_time_s",
        "sim_success",
    ]
    return pd.DataFrame(rows, columns=cols), notes


def sim_agreement(df: pd.DataFrame) -> pd.DataFrame:
    """Per task and condition, on the physics sim rig: the operator's mark against the world's
    predicate (both success, both failure, marked success but not so in the world, the reverse)."""
    sim = df[df["sim_success"].notna()] if "sim_success" in df else df.iloc[0:0]
    rows = []
    for (task, cond), g in sim.groupby(["task", "condition"]):
        mark, world = g["success"].astype(bool), g["sim_success"].astype(bool)
        rows.append(
            {
                "task": task,
                "condition": cond,
                "episodes": len(g),
                "sim_success_rate": float(world.mean()),
                "marked_success_rate": float(mark.mean()),
                "agree": int((mark == world).sum()),
                "marked_success_sim_failure": int((mark & ~world).sum()),
                "marked_failure_sim_success": int((~mark & world).sum()),
                "agreement": float((mark == world).mean()),
            }
        )
    return pd.DataFrame(rows)


def questionnaire_table(sessions) -> pd.DataFrame:
    rows = [
        {"session": s.name, "operator": q["operator"], "condition": q["condition"], "task": q["task"], **q["answers"]}
        for s in sessions
        for q in s.manifest.get("questionnaires", [])
    ]
    return pd.DataFrame(rows, columns=["session", "operator", "condition", "task", *ITEM_KEYS])


def practice_table(sessions) -> pd.DataFrame:
    rows = [
        {"session": s.name, "operator": p["operator"], "modality": p["modality"], "seconds": p["seconds"]}
        for s in sessions
        for p in s.manifest.get("practice", [])
        if p.get("seconds") is not None
    ]
    return pd.DataFrame(rows, columns=["session", "operator", "modality", "seconds"])


def _mean_std(x: pd.Series) -> tuple[float, float, int]:
    x = x.dropna()
    return (float(x.mean()) if len(x) else np.nan, float(x.std(ddof=1)) if len(x) > 1 else np.nan, len(x))


def table_ii(df: pd.DataFrame, by=("task",), time_col: str = "wall_time_s") -> pd.DataFrame:
    """Per group and condition: episodes, successes, success rate, time mean +- std (successful)."""
    rows = []
    for keys, g in df.groupby(list(by) + ["condition"], sort=True):
        keys = keys if isinstance(keys, tuple) else (keys,)
        mean, std, n_ok = _mean_std(g.loc[g["success"], time_col])
        rows.append(
            {
                **dict(zip(list(by) + ["condition"], keys)),
                "episodes": len(g),
                "successes": int(g["success"].sum()),
                "success_rate": float(g["success"].mean()),
                "time_mean_s": mean,
                "time_std_s": std,
            }
        )
    return pd.DataFrame(rows)


def condition_difference(t2: pd.DataFrame, by=("task",)) -> pd.DataFrame:
    """no-preview minus preview, per group: success rate and mean time (positive time: slower
    without preview)."""
    rows = []
    for keys, g in t2.groupby(list(by), sort=True):
        keys = keys if isinstance(keys, tuple) else (keys,)
        c = g.set_index("condition")
        if not set(CONDITIONS) <= set(c.index):
            continue
        rows.append(
            {
                **dict(zip(by, keys)),
                "success_rate_diff": c.loc["no-preview", "success_rate"] - c.loc["preview", "success_rate"],
                "time_mean_diff_s": c.loc["no-preview", "time_mean_s"] - c.loc["preview", "time_mean_s"],
            }
        )
    return pd.DataFrame(rows)


def likert_summary(q: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for item in ITEMS:
        for cond, g in q.groupby("condition", sort=True):
            mean, std, n = _mean_std(g[item.key].astype(float))
            rows.append({"item": item.key, "condition": cond, "n": n, "mean": mean, "std": std})
    return pd.DataFrame(rows, columns=["item", "condition", "n", "mean", "std"])


def practice_summary(p: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for mod, g in p.groupby("modality", sort=True):
        mean, std, n = _mean_std(g["seconds"].astype(float))
        rows.append({"modality": mod, "n": n, "mean_s": mean, "std_s": std})
    return pd.DataFrame(rows, columns=["modality", "n", "mean_s", "std_s"])


def _wilcoxon(a: np.ndarray, b: np.ndarray, min_pairs: int) -> dict:
    from scipy.stats import wilcoxon

    n = len(a)
    if n < min_pairs:
        return {"n": n, "statistic": np.nan, "p": np.nan, "note": f"fewer than {min_pairs} pairs"}
    if np.allclose(a, b):
        return {"n": n, "statistic": np.nan, "p": 1.0, "note": "all pairs equal"}
    r = wilcoxon(a, b)
    return {"n": n, "statistic": float(r.statistic), "p": float(r.pvalue), "note": ""}


def paired_tests(df: pd.DataFrame, q: pd.DataFrame, min_pairs: int = 5, time_col: str = "wall_time_s") -> pd.DataFrame:
    """Within-subject comparisons, preview vs no-preview, one value per operator and condition."""
    rows = []
    for task, g in df.groupby("task", sort=True):
        for measure, values in (
            ("success_rate", g.groupby(["operator", "condition"])["success"].mean()),
            ("time_s", g[g["success"]].groupby(["operator", "condition"])[time_col].mean()),
        ):
            w = values.unstack("condition")
            if not set(CONDITIONS) <= set(w.columns):
                continue
            w = w[list(CONDITIONS)].dropna()
            rows.append(
                {
                    "task": task,
                    "measure": measure,
                    **_wilcoxon(w["preview"].to_numpy(float), w["no-preview"].to_numpy(float), min_pairs),
                }
            )
    if len(q):
        for item in ITEM_KEYS:
            w = q.groupby(["operator", "condition"])[item].mean().unstack("condition")
            if not set(CONDITIONS) <= set(w.columns):
                continue
            w = w[list(CONDITIONS)].dropna()
            rows.append(
                {
                    "task": "all",
                    "measure": item,
                    **_wilcoxon(w["preview"].to_numpy(float), w["no-preview"].to_numpy(float), min_pairs),
                }
            )
    return pd.DataFrame(rows, columns=["task", "measure", "n", "statistic", "p", "note"])


def _fmt(mean, std, digits=1) -> str:
    if mean is None or (isinstance(mean, float) and np.isnan(mean)):
        return "-"
    s = f"{mean:.{digits}f}"
    return s + (f" ± {std:.{digits}f}" if std is not None and not np.isnan(std) else " ± -")


def _save(
    df: pd.DataFrame, out: Path, name: str, index_lines: list[str], title: str, display: pd.DataFrame | None = None
):
    df.to_csv(out / f"{name}.csv", index=False)
    shown = display if display is not None else df
    (out / f"{name}.tex").write_text(shown.to_latex(index=False, na_rep="-", float_format="%.3f"))
    index_lines += [
        f"## {title}",
        "",
        shown.to_markdown(index=False) if len(shown) else "(no data)",
        "",
        f"Files: [{name}.csv]({name}.csv), [{name}.tex]({name}.tex)",
        "",
    ]


def report(sessions: list[Path], out: Path, min_pairs: int = 5) -> dict:
    """Write every table (Markdown, CSV, LaTeX) and plot (PNG) into ``out`` with an index.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ss = load_sessions(sessions)
    df, notes = episode_table(ss)
    q, p = questionnaire_table(ss), practice_table(ss)
    lines = [
        "# Study statistics",
        "",
        f"Sessions: {', '.join(s.name for s in ss)}",
        f"Episodes counted: {len(df)} (times: wall time from start to the outcome mark, "
        "mean ± sample std over successful episodes)",
        "",
    ]
    if notes:
        lines += ["Not counted:", ""] + [f"- {n}" for n in notes] + [""]
    df.to_csv(out / "episodes.csv", index=False)
    lines += ["Every episode: [episodes.csv](episodes.csv)", ""]
    t2 = table_ii(df) if len(df) else pd.DataFrame()
    if len(t2):
        disp = t2.assign(
            success=[f"{r.successes}/{r.episodes} ({100 * r.success_rate:.0f}%)" for r in t2.itertuples()],
            time_s=[_fmt(r.time_mean_s, r.time_std_s) for r in t2.itertuples()],
        )[["task", "condition", "success", "time_s"]]
        _save(t2, out, "table_ii", lines, "Table II: success rate and execution time per task and condition", disp)
        diff = condition_difference(t2)
        if len(diff):
            _save(diff, out, "table_ii_difference", lines, "Difference, no-preview minus preview")
    agree = sim_agreement(df) if len(df) else pd.DataFrame()
    if len(agree):
        _save(
            agree,
            out,
            "sim_agreement",
            lines,
            "Sim rig: the operator's mark against the world's success predicate (their agreement)",
        )
    if len(df) and df["end_effector"].nunique() > 1:
        t3 = table_ii(df, by=("end_effector", "task"))
        disp = t3.assign(
            success=[f"{r.successes}/{r.episodes} ({100 * r.success_rate:.0f}%)" for r in t3.itertuples()],
            time_s=[_fmt(r.time_mean_s, r.time_std_s) for r in t3.itertuples()],
        )[["end_effector", "task", "condition", "success", "time_s"]]
        _save(t3, out, "table_iii", lines, "Table III: per end effector", disp)
    lk = likert_summary(q) if len(q) else pd.DataFrame()
    if len(lk):
        disp = lk.assign(rating=[_fmt(r.mean, r.std, 2) for r in lk.itertuples()])[["item", "condition", "n", "rating"]]
        _save(lk, out, "workload", lines, "Workload (Likert 1-5, mean ± std)", disp)
        fig, ax = plt.subplots(figsize=(8, 4))
        conds = sorted(lk["condition"].unique())
        x = np.arange(len(ITEM_KEYS))
        for k, cond in enumerate(conds):
            sub = lk[lk["condition"] == cond].set_index("item").reindex(ITEM_KEYS)
            ax.bar(
                x + (k - (len(conds) - 1) / 2) * 0.38,
                sub["mean"],
                0.38,
                yerr=sub["std"].fillna(0),
                capsize=3,
                label=cond,
            )
        ax.set_xticks(x, [k.replace("_", "\n") for k in ITEM_KEYS])
        ax.set_ylim(0, 5.5)
        ax.set_ylabel("rating (1-5)")
        ax.legend()
        ax.set_title("Workload per item and condition")
        fig.tight_layout()
        fig.savefig(out / "workload.png", dpi=120)
        plt.close(fig)
        lines += ["![workload](workload.png)", ""]
    ps = practice_summary(p) if len(p) else pd.DataFrame()
    if len(ps):
        disp = ps.assign(time_s=[_fmt(r.mean_s, r.std_s) for r in ps.itertuples()])[["modality", "n", "time_s"]]
        _save(ps, out, "practice", lines, "Practice time until ready, per modality (s)", disp)
        fig, ax = plt.subplots(figsize=(6, 4))
        mods = sorted(p["modality"].unique())
        ax.boxplot([p.loc[p["modality"] == m, "seconds"].to_numpy(float) for m in mods])
        ax.set_xticks(range(1, len(mods) + 1), mods)
        ax.set_ylabel("practice time (s)")
        ax.set_title("Practice time per modality")
        fig.tight_layout()
        fig.savefig(out / "practice.png", dpi=120)
        plt.close(fig)
        lines += ["![practice](practice.png)", ""]
    tests = paired_tests(df, q, min_pairs) if len(df) else pd.DataFrame()
    if len(tests):
        _save(
            tests,
            out,
            "paired_tests",
            lines,
            f"Paired tests across operators (Wilcoxon signed-rank, at least {min_pairs} pairs)",
        )
    (out / "index.md").write_text("\n".join(lines))
    summary = {
        "episodes": len(df),
        "not_counted": len(notes),
        "out": str(out),
        "files": sorted(p.name for p in out.iterdir()),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
