"""A trained agent's model card (``model_card.json`` and ``model_card.md``) and the evaluation table
that ``rig eval`` prints and the card holds."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def format_table(summaries: list[dict[str, Any]]) -> str:
    """One row per summary (e.g. with and without the CBF layer)."""
    head = f"{'layer':<8} {'episodes':>8} {'success':>9} {'collisions':>10} {'mean reward':>12} {'mean steps':>10}"
    lines = [head, "-" * len(head)]
    for s in summaries:
        rate = "-" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %"
        coll = "-" if s["collisions"] is None else str(s["collisions"])
        layer = {"cbf": "CBF on", "no_cbf": "CBF off"}.get(s["layer"], s["layer"])
        lines.append(f"{layer:<8} {s['episodes']:>8d} {rate:>9} {coll:>10} {s['mean_reward']:>12.2f} "
                     f"{s['mean_steps']:>10.1f}")
        cw = s.get("crosswalk")
        if cw:
            lines.append(f"{'':<8} crosswalk occupied in {cw['occupied_episodes']} episodes: stopped before it in "
                         f"{cw['stopped_before_in']} ({'every one' if cw['holds'] else 'NOT every one'})")
    return "\n".join(lines)


def write_model_card(out: Path, card: dict) -> None:
    """``model_card.json`` and its Markdown rendering ``model_card.md`` in ``out``."""
    (out / "model_card.json").write_text(json.dumps(card, indent=2) + "\n")
    (out / "model_card.md").write_text(render_model_card(card))


def _or_dash(value) -> str:
    return "-" if value is None else str(value)


def render_model_card(card: dict) -> str:
    tr = card["training"]
    last = tr["last_100_episodes"]
    lines = [f"# Model card: {card['preset'].upper()} on {card['task']} (`{card['env_id']}`), seed {card['seed']}", "",
             f"Weights: `{card['weights']}` ({card['weights_bytes']} bytes; "
             f"observation {card['observation_shape']}, {card['n_actions']} actions). "
             "Load with `ecu.policy.NumpyPolicy.load(path)`; `act(obs) -> int`.", "",
             f"Reproduce: `{card['command']}`", "", "## Settings", "", "| setting | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in card["settings"].items()]
    if card.get("env_kwargs"):
        lines += ["", "Training environment: `gymnasium.make(" + repr(card["env_id"]) + ", "
                  + ", ".join(f"{k}={v!r}" for k, v in card["env_kwargs"].items())
                  + ")`; evaluated with the task's defaults."]
    lines += ["", "## Training", "",
              f"- steps: {tr['steps']}, episodes: {tr['episodes']}, learning steps: {tr['learning_steps']}",
              f"- CPU time: {tr['cpu_time_s']} s (time.process_time), wall time: {tr['wall_time_s']} s, "
              f"{tr['steps_per_s']} steps/s",
              f"- last 100 episodes: mean reward {last['mean_reward']}, mean steps {last['mean_steps']}, "
              f"success rate {_or_dash(last['success_rate'])}, collision rate {_or_dash(last['collision_rate'])}",
              f"- logs: `{card['logs']['episodes']}` (per episode), `{card['logs']['learning']}` (per learning steps)",
              ""]
    for key, name in card.get("curves", {}).items():
        lines.append(f"![{key}]({name})")
    inf = card.get("inference")
    if inf:
        lines += ["", "## Inference time per decision (one observation, one CPU thread)", "",
                  "| runtime | median [us] | p99 [us] |", "|---|---|---|",
                  f"| numpy | {inf['numpy']['median_us']} | {inf['numpy']['p99_us']} |",
                  f"| torch | {inf['torch']['median_us']} | {inf['torch']['p99_us']} |", "",
                  f"{inf['decisions']} decisions each; torch / numpy (median): {inf['torch_over_numpy_median']}"]
    lines += ["", "## Evaluation", ""]
    if card.get("evaluation"):
        lines += ["```", format_table(list(card["evaluation"].values())), "```"]
    else:
        lines.append(f"Not run yet: `rig eval {card['task']} --weights {card['weights']} --update-card` "
                     "(and again with `--no-cbf`).")
    lines += ["", f"Versions: {card['versions']}; created {card['created']}.", ""]
    return "\n".join(lines)
