"""Options and helpers shared by every command."""

from __future__ import annotations

from typing import Any

import typer

from ..config import load_preset

PresetOpt = typer.Option(
    "quick", "--preset", help="Preset name (smoke, quick, cpu, paper) or a path to a preset YAML file."
)
SetOpt = typer.Option(
    None,
    "--set",
    help="Override a preset value, e.g. --set fitness.iterations=500 (repeatable). "
    "Values are parsed as YAML; unknown keys are an error.",
)


def load_config(preset: str, sets: list[str] | None) -> dict[str, Any]:
    """The preset with the command line's ``--set`` overrides applied."""
    return load_preset(preset, sets or [])
