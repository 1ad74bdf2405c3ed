"""Regenerate the result tables from bench/results/*.json (no hand-typed numbers).

    python bench/report.py     # the full tables in docs/results.md and docs/pixels.md, the summary table in README.md
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ROOT, train_minutes  # noqa: E402

from seqrl.data.scores import normalized_score, reference_returns  # noqa: E402

START, END = "<!-- results:start -->", "<!-- results:end -->"
SUMMARY_START, SUMMARY_END = "<!-- summary:start -->", "<!-- summary:end -->"
PIXELS_START, PIXELS_END = "<!-- pixels:start -->", "<!-- pixels:end -->"
PIXEL_SWEEPS = {  # bench/results/<name>/sweep.json -> the command that made it (models from bench/pixel_quality.py)
    "sweep-dt-car-noise0.4": "seqrl sweep models/bench-pixels/car-noise0.4-dt-s0-1500 --targets 0 100 200 400 "
                             "--episodes 3 --seed 2000",
    "sweep-dt-breakout-eps0.3": "seqrl sweep models/bench-pixels/breakout-eps0.3-dt-s0-1500 --target-range 5 45 5 "
                                "--episodes 4 --seed 2000 --max-episode-steps 5000",
}
SUMMARY_HEADS = {"bc": "BC", "bc10": "10%BC", "rvs-r": "RvS-R", "rvs-r-best": "RvS-R, data's best target",
                 "dt": "DT", "dt-ema": "DT, --ema 0.999", "tt": "TT", "tt-band": "TT, --attention-band 1",
                 "hf-dt": "peer: HF DT"}


def load(name: str):
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def fmt_machine(m: dict) -> str:
    load = f", load average {m['load_15min']:g}" if "load_15min" in m else ""
    return f"{m['date']}, {m['cores']}-core {m['cpu']}, torch {m['torch']}{load}"


HEAD_LABELS = {
    "dt": "seqrl DT (windows start at the drawn step: the default)",
    "dt-end": "seqrl DT, `--window-anchor end` (earlier forward)",
    "dt-gpt2model": "seqrl DT, earlier forward (transformers GPT2Model's, torch dropout)",
    "dt-ema": "seqrl DT, `--ema 0.999` (the average evaluated and saved)",
    "dt-lin": "seqrl DT, `--schedule linear` (learning rate to 0 at the last step)",
    "hf-dt": "peer: transformers DecisionTransformerModel, HF-blog training and rollout",
    "tt": "seqrl TT (beam 32, horizon 4, 1 context transition; medium-replay seed 0 trained with the earlier forward)",
    "rvs-r": "seqrl RvS-R", "bc": "seqrl BC",
    "rvs-r-best": "seqrl RvS-R at seqrl's default target, the best return in the training data",
    "bc10": "seqrl 10%BC",
    "dt-band": "seqrl DT, `--attention-band 20 --context-len 60 --batch-size 22` (evaluated by KV stream)",
    "tt-band": "seqrl TT, `--attention-band 1` (planned by KV stream; beam 32, horizon 4, 1 context transition)",
}


def display_command(command: str) -> str:
    """The command without --work/--json/--data/--datasets-json, which only say where a run kept its files."""
    words, out = command.split(), []
    skip = False
    for w in words:
        if skip:
            skip = False
        elif w in ("--work", "--json", "--data", "--datasets-json"):
            skip = True
        elif out and out[-1] == "--baseline":  # a local checkout's path
            out.append("CHECKOUT")
        else:
            out.append(w)
    return " ".join(out)


def quality_section(q: dict) -> list[str]:
    commands = sorted({display_command(r["command"]) for r in q["rows"]})
    out = ["### Quality: Hopper-v5 shared datasets", "",
           f"({fmt_machine(q['machine'])}) Normalized score (D4RL hopper references) of the last model, 10 episodes "
           "at target 3600, mean +/- std over seeds; wall time of one training run on one thread (with its CPU "
           "time where recorded: several runs shared the 2 cores, which stretches the wall time). Produced by:", "",
           *[f"    {c}" for c in commands], "",
           "| dataset | head | steps | seeds | normalized score | per seed | mean return | best checkpoint | "
           "train min |", "|---|---|---|---|---|---|---|---|---|"]
    rows = q["rows"]
    for key in sorted({(r["dataset"], r["head"], r["steps"]) for r in rows}):
        cell = sorted((r for r in rows if (r["dataset"], r["head"], r["steps"]) == key), key=lambda r: r["seed"])
        ns = np.array([r["normalized_score"] for r in cell])
        ret = np.array([r["mean_return"] for r in cell])
        best = [r["best_normalized_score"] for r in cell if "best_normalized_score" in r]
        best_text = "-" if not best else f"{np.mean(best):.1f}" + (
            f" ({len(best)} of {len(cell)} seeds)" if len(best) < len(cell) else "")
        targets = sorted({r["target"] for r in cell})
        label = HEAD_LABELS.get(key[1], key[1]) + ("" if targets == [3600.0] else
                                                   f" (target {', '.join(f'{t:.0f}' for t in targets)})")
        out.append(f"| {key[0]} | {label} | {key[2]} | "
                   f"{', '.join(str(r['seed']) for r in cell)} | "
                   f"{ns.mean():.1f} +/- {ns.std():.1f} | {', '.join(f'{x:.1f}' for x in ns)} | "
                   f"{ret.mean():.0f} | {best_text} | {train_minutes(cell)} |")
    return out + ["", "Best checkpoint: the highest of the periodic evaluations during training (every steps/5 "
                  "steps, 10 episodes on other episode seeds than the final evaluation), mean over the seeds "
                  "that have them; picked on its own episodes, so optimistic. Runs from before these "
                  "evaluations show -.", ""]


def relative(path: str) -> str:
    p = Path(path)
    return str(p.relative_to(ROOT)) if p.is_absolute() and p.is_relative_to(ROOT) else path


def plan_section(plan: dict) -> list[str]:
    models = plan["models"]
    out = [f"`python bench/plan_throughput.py` ({fmt_machine(plan['machine'])}, {plan['threads']} thread, "
           f"n_expand {plan['n_expand']}, window {plan['plan_window']} transitions, Hopper-v5, one env, planning "
           f"the same states both ways; the paper's TT: `{relative(models['window'])}`, the banded one: "
           f"`{relative(models['banded'])}`):", "",
           "| TT | beam | horizon | context transitions | cached ms / env step | uncached ms / env step | speedup | "
           "same actions | cached time in whole-window forwards |", "|---|---|---|---|---|---|---|---|---|"]
    forms = {"window": "paper (window cache)", "banded": "`--attention-band 1` (stream)"}
    for r in plan["settings"]:
        out.append(f"| {forms[r['form']]} | {r['beam_width']} | {r['horizon']} | {r['plan_context']} | "
                   f"{r['cached_ms_per_step']:.0f} | {r['uncached_ms_per_step']:.0f} | {r['speedup']:.1f}x | "
                   f"{r['same_actions']} | {100 * r['cached_window_recompute_share']:.0f}% |")
    w, d = plan["plan_window"], plan["transition_dim"]
    out += ["", f"Where the plan outgrows the window ({w} transitions of {d} tokens), the paper's crop moves it "
            "by a whole transition once per imagined transition, and then every token's position and visible "
            "set change: an exact cache of the paper's TT recomputes the window there, for every beam, so its gain "
            f"is about {d}x at most (the uncached path runs {d} window forwards per transition, the cached one at "
            "least one). A TT trained with `--attention-band 1` sees only the latest transition's worth of tokens at "
            "each layer and has no position embedding, so a token computes the same wherever the window starts: "
            "the planner streams it, one token per call through a sliding cache, and only the real context is a "
            "whole-window forward. What remains of its time is the one-token steps' small GEMMs and per-call "
            "overhead.",
            "", f"Peak RSS {plan['peak_rss_mb']:.0f} MB.", "",
            "Largest logit difference between the two paths over three transitions of a sliding window: " +
            ", ".join(f"{forms[f]} {g:.1e}" for f, g in plan["max_logit_difference"].items()) +
            " (float rounding; the same actions are not guaranteed where a beam search of thousands of draws meets "
            "a near-tie)."]
    return out + [""]


def speed_section(train: dict | None, ev: dict | None, samp: dict | None) -> list[str]:
    out = ["### Speed", ""]
    if train:
        s = train["steps_per_s"]
        flags = " --compile" if "seqrl_fp32_compiled" in s else ""
        out += [f"`python bench/train_throughput.py{flags} --json bench/results/train_throughput.json` "
                f"({fmt_machine(train['machine'])}, {train['threads']} thread, DT paper config, batch "
                f"{train['batch_size']}, median of {len(train['all_rates']['hf_fp32'])} alternating runs):", "",
                "| training step | steps/s | ms/step | GFLOP/step executed | GFLOP/s | vs HF |",
                "|---|---|---|---|---|---|"]
        for k, label in (("hf_fp32", "transformers DecisionTransformerModel, fp32"), ("seqrl_fp32", "seqrl DT, fp32"),
                         ("seqrl_bf16", "seqrl DT, bf16 autocast"),
                         ("seqrl_fp32_compiled", "seqrl DT, fp32, torch.compile")):
            if k not in s:
                continue
            out.append(f"| {label} | {s[k]:.2f} | {1000 / s[k]:.0f} | {train['executed_gflop_per_step'][k]:.1f} | "
                       f"{train['achieved_gflops'][k]:.0f} | "
                       f"{s[k] / s['hf_fp32']:.2f}x |")
        out += ["", f"The model's work per step is {train['gflop_per_step']:.1f} GFLOP; seqrl's last block computes "
                "only the state tokens the loss reads, and its dropout draws 16 random bits per element. A "
                f"256x256 fp32 GEMM runs at {train['gemm_256_gflops']:.0f} GFLOP/s on the same core.", ""]
        est = train.get("schedule_estimate")
        if est:
            work = train["executed_gflop_per_step"]["seqrl_fp32"]
            out += [f"`--schedule-estimate`: `seqrl train` itself (DT defaults, 64 windows per optimizer step), "
                    f"{est['steps']} steps per layout, median of its logged rates, and the wall time the DT paper's "
                    "100,000 steps would take:", "",
                    "| layout | precision | steps/s | GFLOP/s | hours for 100k steps |", "|---|---|---|---|---|"]
            for r in est["rows"]:
                out.append(f"| {r['layout']} | {r['precision']} | {r['steps_per_s']:.2f} | "
                           f"{r['steps_per_s'] * work:.0f} | {r['hours_for_100k']:.1f} |")
            out += ["", f"One hour for 100k steps needs {100_000 * work / 3600:.0f} GFLOP/s of DT's {work:.1f} GFLOP "
                    "per step, sustained.", ""]
    if ev:
        command = display_command(ev.get("command", "python bench/eval_throughput.py")) + \
            " --json bench/results/eval_throughput.json"
        out += [f"`{command}` "
                f"({fmt_machine(ev['machine'])}, Hopper-v5, {ev['model']}):", "",
                "| rollout | env steps/s | time in env.step |", "|---|---|---|",
                f"| HF blog loop (1 env, K-step window re-fed, no cache) | {ev['hf_loop']['env_steps_per_s']:.0f} | "
                f"{100 * ev['hf_loop']['env_step_share']:.0f}% |",
                f"| seqrl evaluator ({ev['num_envs']} envs, one batched exact forward) | "
                f"{ev['seqrl']['env_steps_per_s']:.0f} | {100 * ev['seqrl']['env_step_share']:.0f}% |"]
        st = ev.get("seqrl_streamed")
        if st:
            out += [f"| seqrl evaluator ({ev['num_envs']} envs), DT with `--attention-band "
                    f"{st['attention_band']}`, key/value stream | {st['env_steps_per_s']:.0f} | "
                    f"{100 * st['env_step_share']:.0f}% |", "",
                    f"Speedup over the HF loop: {ev['recompute_speedup_vs_hf_loop']:.1f}x recomputing the window, "
                    f"{st['speedup_vs_hf_loop']:.1f}x streaming a banded model ({st['model']}). The stream is exact: "
                    f"over {st['exactness']['envs']} envs x {st['exactness']['steps']} steps its actions differ from "
                    f"recomputing the model's {st['context_len']}-step training window by at most "
                    f"{st['exactness']['max_action_diff']:.1e}"
                    + (" (random weights at GPT-2's init, where every window agrees closely: a weak check)."
                       if st["model"] == "random weights" else ".")]
            if "policy_us_per_env_step" in st:
                flops = (f", for {st['model_mflop_per_env_step']:.1f} MFLOP of model work (the window: "
                         f"{ev['seqrl']['model_mflop_per_env_step']:.0f})" if "model_mflop_per_env_step" in st else "")
                out += ["", f"Per env step the stream spends {st['policy_us_per_env_step']:.0f} us in the policy and "
                        f"the loop{flops}, and {st['env_us_per_env_step']:.0f} us in `env.step` (recomputing the "
                        f"window: {ev['seqrl']['policy_us_per_env_step']:.0f} us in the policy)."]
            if "call_profile_1_env" in st:
                cp, one = st["call_profile"], st["call_profile_1_env"]
                steady = cp["us_per_call"] / cp["num_envs"]
                env_us = st["env_us_per_env_step"]
                out += ["", f"Where the policy's time goes: one streamed `act()` for {cp['num_envs']} envs takes "
                        f"{cp['us_per_call']:.0f} us and makes {cp['torch_calls_per_call']} PyTorch calls (functions "
                        f"and tensor methods, indexing included: {cp['us_per_torch_call']:.1f} us each), while its "
                        f"{st['model_mflop_per_env_step'] * cp['num_envs']:.0f} MFLOP would take "
                        f"{st['model_mflop_per_env_step'] * cp['num_envs'] / ev['gemm_256_gflops'] * 1e3:.0f} "
                        "us at the "
                        f"GEMM rate; for 1 env the call takes {one['us_per_call']:.0f} us. So a call costs mostly "
                        f"per-call overhead. With all {cp['num_envs']} envs stepping that is {steady:.0f} us per "
                        f"env step against {env_us:.0f} us in `env.step`: {100 * env_us / (env_us + steady):.0f}% of "
                        f"the time in the env. Over the whole evaluation the calls step {st['mean_envs_per_call']:.1f} "
                        "envs on average, because the last episodes finish one by one, hence the share in the table."]
            vs = ev.get("streamed_vs_baseline")
            if vs:
                out += ["", f"Against the code of commit {vs['baseline_commit']} on the same model, {vs['episodes']} "
                        f"episodes, median of {vs['repeats']} alternating runs, each in a fresh process: "
                        f"{100 * vs['seqrl']['env_step_share']:.0f}% of the wall in `env.step` against "
                        f"{100 * vs['baseline']['env_step_share']:.0f}%, {vs['seqrl']['env_steps_per_s']:.0f} env "
                        f"steps/s against {vs['baseline']['env_steps_per_s']:.0f}."]
        else:
            out += ["", f"Speedup {ev['speedup_vs_hf_loop']:.1f}x."]
        if "exact_ceiling_speedup" in ev:
            sq = ev["seqrl"]
            out += ["", f"The exact window costs {sq['model_mflop_per_env_step']:.0f} MFLOP per env step, run at "
                    f"{sq['model_gflops']:.0f} GFLOP/s (a 256x256 GEMM: {ev['gemm_256_gflops']:.0f}). Even at the "
                    "GEMM rate with no other cost, recomputing the window would reach "
                    f"{ev['exact_ceiling_env_steps_per_s']:.0f}"
                    f" env steps/s, {ev['exact_ceiling_speedup']:.1f}x the HF loop."]
        cand = ev.get("fast_path_candidates")
        if cand:
            out += ["", "Why a paper DT (no band) is evaluated by recomputing each window rather than by a "
                    "shortcut: on the same histories, from step K on, the shortcuts move the actions off the "
                    "exact model by",
                    "", "| shortcut | max abs action difference | median per step |", "|---|---|---|"]
            out += [f"| {name.replace('_', ' ')} | {d['max_action_diff']:.1e} | {d['median_action_diff']:.1e} |"
                    for name, d in cand.items()]
            out += ["", "against a bar of 1e-3 for calling a shortcut exact. (The sliding cache keeps each token's "
                    "deeper-layer keys/values from when it was computed, while tokens now out of the window were "
                    "still visible.)"]
        out += [""]
    rss = {name: d["peak_rss_mb"] for name, d in (("training", train), ("evaluation", ev), ("sampler", samp))
           if d and "peak_rss_mb" in d}
    if rss:
        out += ["Peak RSS of the bench processes: " + ", ".join(f"{k} {v:.0f} MB" for k, v in rss.items()) + ".", ""]
    if samp:
        out += [f"`python bench/sampler_throughput.py`: {samp['batches_per_s']:,.0f} batches/s on {samp['dataset']} "
                f"({samp['transitions']:,} transitions), {100 * samp['sampling_share_of_step']:.1f}% of a DT "
                "training step.", ""]
    return out


def tt_train_section(tt: dict, prof: dict | None = None) -> list[str]:
    baseline = f" against the code of commit {tt['baseline']} (`baseline`)" if tt.get("baseline") else ""
    out = [f"`{display_command(tt['command'])}` ({fmt_machine(tt['machine'])}, one thread, each configuration in "
           f"its own process, alternating{baseline}, the mean of its timed steps after a warm-up step; GFLOP/s "
           "against the 256x256 GEMM measured in the same process):", "",
           "| code | env dims | batch 256 as | precision | s / step | GFLOP / step | GFLOP/s | share of GEMM "
           "| peak RSS MB |", "|---|---|---|---|---|---|---|---|---|"]
    layouts = {"256": "one batch", "64x4": "4 x 64 accumulated"}
    for r in tt["rows"]:
        out.append(f"| {r['code']} | {r['env']} | {layouts[r['layout']]} | {'bf16' if r['bf16'] else 'fp32'} | "
                   f"{r['seconds_per_step']:.1f} | {r['gflop_per_step']:.0f} | {r['gflops']:.1f} | "
                   f"{100 * r['share_of_gemm']:.0f}% (GEMM {r['gemm_256_gflops']:.0f}) | {r['peak_rss_mb']:.0f} |")
    for r in (prof or {}).get("rows", []):
        if "profile" in r:
            out += ["", f"`{display_command(prof['command'])}`: where one {r['env']} fp32 step "
                    f"({layouts[r['layout']]}, {r['seconds_per_step']:.1f} s, {100 * r['share_of_gemm']:.0f}% of the "
                    "GEMM) spends its time (torch profiler, self CPU time): "
                    + ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["profile"].items()) + "."]
    speedups = "; ".join(f"{env}: " + ", ".join(f"{x:.2f}x as {layouts[k]}" for k, x in by.items())
                         for env, by in tt.get("speedup_vs_baseline", {}).items())
    return out + ["", "The paper's TT config: 4 layers, 4 heads, embed 128, 100 bins, 10-transition sequences, "
                  "attention dropout 0.1, batch 256 (`--batch-size 64 --grad-accum 4` accumulates it in four "
                  "micro-batches). A GEMM rate that differs between rows is the machine's load during that run; "
                  "each row's share is against its own." + (f" fp32 step time, baseline / seqrl: {speedups}."
                                                            if speedups else ""), ""]


def val_signal_section(v: dict) -> list[str]:
    out = ["### Held-out action error against the rollout score", "",
           "`bench/val_signal.py` trains with `--val-fraction` and periodic rollouts, and compares "
           "`val/action_mse` on the held-out episodes with the normalized rollout score at each log point "
           f"({fmt_machine(v['machine'])}):", "",
           *[f"    {c}" for c in sorted({display_command(r["command"]) for r in v["rows"]})], "",
           "| dataset | head | seed | steps | points | Spearman(val/action_mse, score) | score at the lowest "
           "val/action_mse (step) | best score | last score |", "|---|---|---|---|---|---|---|---|---|"]
    for r in v["rows"]:
        out.append(f"| {r['dataset']} | {SUMMARY_HEADS.get(r['head'], r['head'])} | {r['seed']} | {r['steps']} | "
                   f"{len(r['points'])} | {r['spearman_val_mse_vs_score']:+.2f} | {r['score_at_lowest_val_mse']:.1f} "
                   f"({r['step_of_lowest_val_mse']}) | {r['best_score']:.1f} | {r['last_score']:.1f} |")
    out += ["", "A negative correlation means a lower held-out error goes with a higher score. Each rollout is "
            f"{v['rows'][0]['episodes']} episodes at the data's best return.", ""]
    for r in v["rows"]:
        out += [f"{r['head']} on {r['dataset']}, seed {r['seed']}: " + ", ".join(
            f"step {p['step']}: val {p['val_action_mse']:.4f} / score {p['normalized_score']:.1f}"
            for p in r["points"]), ""]
    return out


def kill_section(k: dict) -> list[str]:
    kinds = ", ".join(f"{v} {name}" for name, v in k["leftover_kinds"].items())
    return [f"`{display_command(k['command'])}` ({fmt_machine(k['machine'])}): {k['identical']}/{k['total']} runs "
            f"killed with SIGKILL ({k['kills']} kills, every third trial twice; {k['steps']} steps, a checkpoint "
            "every step) "
            "and resumed ended with the uninterrupted run's weights, optimizer state, RNG and scheduler bit "
            f"for bit, with no incomplete visible step-N. Kills that left a hidden leftover: {kinds}.", ""]


def summary_table(q: dict) -> list[str]:
    """One row per dataset, one column per head with a run: the (steps) cell with the most seeds, then the most
    steps."""
    rows = q["rows"]
    datasets = sorted({r["dataset"] for r in rows})
    heads = [h for h in SUMMARY_HEADS if any(r["head"] == h for r in rows)]  # those with a run
    out = ["| dataset | " + " | ".join(SUMMARY_HEADS[h] for h in heads) + " |", "|---|" + "---|" * len(heads)]
    for d in datasets:
        cells = []
        for head in heads:
            by_steps: dict[int, list[float]] = {}
            for r in rows:
                if r["dataset"] == d and r["head"] == head:
                    by_steps.setdefault(r["steps"], []).append(r["normalized_score"])
            if not by_steps:
                cells.append("-")
                continue
            steps = max(by_steps, key=lambda k: (len(by_steps[k]), k))
            x = np.array(by_steps[steps])
            cells.append(f"{x.mean():.1f} +/- {x.std():.1f} ({len(x)}, {steps // 1000}k)")
        out.append(f"| {d} | " + " | ".join(cells) + " |")
    return out + ["", "(seeds, training steps) in brackets."]


def pixel_sections(datasets: dict | None, quality: dict | None, speed: dict | None) -> list[str]:
    """docs/pixels.md's figures: the datasets' returns per behaviour, the quality table, the training speed."""
    out = [""]
    if datasets:
        out += ["### Datasets", "", "`python bench/pixel_quality.py` collects them (`seqrl collect`, seed 0); "
                "return per episode:", "", "| dataset | env | behaviour | episodes | transitions | return mean +/- std "
                "| min .. max | bytes per transition |", "|---|---|---|---|---|---|---|---|"]
        for name, d in datasets.items():
            out.append(f"| {name} | {d['env_id']} | {d['behaviour']} | {d['episodes']} | {d['transitions']} | "
                       f"{d['return_mean']:.1f} +/- {d['return_std']:.1f} | {d['return_min']:.1f} .. "
                       f"{d['return_max']:.1f} | {d['bytes'] / d['transitions']:.0f} |")
        out.append("")
    if quality:
        commands = sorted({display_command(r["command"]) for r in quality["rows"]})
        out += ["### Quality", "", f"{', '.join(f'`{c}`' for c in commands)} ({fmt_machine(quality['machine'])}): "
                "the last model, 10 episodes on fixed seeds (1000...), mean +/- std over the episodes of one "
                "training seed; DT commanded with the target shown.", "",
                "| dataset | head | steps | target | return mean +/- std | human-normalized | train min |",
                "|---|---|---|---|---|---|---|"]
        for r in quality["rows"]:
            score = r.get("normalized_score")
            if score is None:  # data collected before seqrl knew the game's references: the same formula
                score = normalized_score(r["mean_return"], *reference_returns(r["env_id"]))
            norm = "-" if score is None else f"{score:.1f}"
            target = f"{r['target']:g}" if r["head"] == "dt" else "-"
            out.append(f"| {r['dataset']} | {SUMMARY_HEADS.get(r['head'], r['head'])} | {r['steps']} | {target} | "
                       f"{r['mean_return']:.1f} +/- {r['std_return']:.1f} | {norm} | {r['train_seconds'] / 60:.0f} |")
        out.append("")
    for name, command in PIXEL_SWEEPS.items():
        sweep = load(f"{name}/sweep")
        if sweep:
            out += [f"### Sweep: {name}", "", f"`{command}`, the DT above ({sweep['env_id']}; the data's "
                    f"returns span {sweep['data_return_min']:.1f} .. {sweep['data_return_max']:.1f}):", "",
                    "| commanded | achieved mean +/- std | episodes |", "|---|---|---|",
                    *[f"| {r['target']:g} | {r['mean']:.1f} +/- {r['std']:.1f} | {r['episodes']} |"
                      for r in sweep["rows"]],
                    "", f"![{name}](../bench/results/{name}/sweep.png)", ""]
    if speed:
        out += ["### Training speed", "", f"`python bench/pixel_train_throughput.py` ({fmt_machine(speed['machine'])},"
                f" {speed['threads']} thread): batch {speed['batch_size']} x context {speed['context_len']} stacks of "
                f"{'x'.join(map(str, speed['frame']))}, {speed['gflop_per_step']:.1f} GFLOP per step "
                f"({100 * speed['cnn_share_of_flops']:.0f}% in the CNN), 256x256 GEMM "
                f"{speed['gemm_256_gflops']:.0f} GFLOP/s in the same run:", "",
                "| precision | steps/s | GFLOP/s | share of GEMM |", "|---|---|---|---|"]
        for k, v in speed["steps_per_s"].items():
            g = speed["achieved_gflops"][k]
            out.append(f"| {k} | {v:.2f} | {g:.1f} | {100 * g / speed['gemm_256_gflops']:.0f}% |")
        out += ["", f"{speed['bytes_per_transition']} bytes per stored transition (whole stacks: "
                f"{speed['bytes_per_transition_stacks_stored']}); peak RSS {speed['peak_rss_mb']:.0f} MB.", ""]
    return out


def replace_block(path: Path, start: str, end: str, lines: list[str]) -> None:
    text = path.read_text()
    if start not in text or end not in text:
        raise SystemExit(f"{path} has no {start} ... {end} block")
    head, rest = text.split(start, 1)
    path.write_text(head + "\n".join([start, *lines, end]) + rest.split(end, 1)[1])


def main() -> None:
    lines = [""]
    q = load("quality")
    if q:
        lines += quality_section(q)
    lines += speed_section(load("train_throughput"), load("eval_throughput"), load("sampler_throughput"))
    plan = load("plan_throughput")
    if plan:
        lines += plan_section(plan)
    tt = load("tt_train_throughput")
    if tt:
        lines += ["### Trajectory Transformer training", "", *tt_train_section(tt, load("tt_train_profile"))]
    val = load("val_signal")
    if val:
        lines += val_signal_section(val)
    kills = load("kill_resume")
    if kills:
        lines += ["### Killed and resumed", "", *kill_section(kills)]
    replace_block(ROOT / "docs" / "results.md", START, END, lines)
    if q:
        replace_block(ROOT / "README.md", SUMMARY_START, SUMMARY_END, summary_table(q))
    replace_block(ROOT / "docs" / "pixels.md", PIXELS_START, PIXELS_END,
                  pixel_sections(load("pixel_datasets"), load("pixel_quality"), load("pixel_train_throughput")))
    print("docs/results.md, docs/pixels.md and README.md results updated")


if __name__ == "__main__":
    main()
