"""The contact models of the torch and native hexapod backends, by name.

A model is a full set of the contact settings (``CONTACT_KEYS``) of
``TorchHexapodSimulator`` and ``NativeHexapodSimulator``; explicit settings passed beside a
model's name override its values. A name never changes meaning (run configs hold the name):
a new model gets a new name.

- ``dart-pivoting`` (the default): DART's friction rule (mu 1, each tangential impulse
  bounded by mu times the current normal impulse), 10 over-relaxed Gauss-Seidel sweeps, then
  the box LCP solved exactly by principal pivoting (``pivoting.py``). Of the models, the
  closest to DART on the ensemble protocol (docs/hexapod_validation.md, "Against a DART ensemble").
- ``coulomb``: the first model, the default of runs made before the ``contact`` option
  existed: an effective mu of 0.6 on a Coulomb cone, 6 plain sweeps, no exact solve.
- ``dart``: DART's friction rule with 25 over-relaxed sweeps, no exact solve.
- ``dart-converged``: the same with 100 sweeps.
"""

from __future__ import annotations

EFFECTIVE_FRICTION = 0.6  # the coulomb model's friction coefficient
CONTACT_KEYS = ("friction", "friction_rule", "iterations", "relaxation", "pivots")
CONTACT_MODELS: dict[str, dict] = {
    "dart-pivoting": {"friction": 1.0, "friction_rule": "dart", "iterations": 10, "relaxation": 1.3, "pivots": 40},
    "coulomb": {"friction": EFFECTIVE_FRICTION, "friction_rule": "coulomb", "iterations": 6, "relaxation": 1.0,
                "pivots": 0},
    "dart": {"friction": 1.0, "friction_rule": "dart", "iterations": 25, "relaxation": 1.3, "pivots": 0},
    "dart-converged": {"friction": 1.0, "friction_rule": "dart", "iterations": 100, "relaxation": 1.3, "pivots": 0},
}
DEFAULT_CONTACT = "dart-pivoting"
# What a hexapod config without a ``contact`` entry means: it was written before the option
# existed, when the simulators' defaults were the coulomb model.
LEGACY_CONTACT = "coulomb"


def contact_settings(contact: str = DEFAULT_CONTACT, **overrides) -> dict:
    """The settings of model ``contact`` with ``overrides`` (those not None) in their place.

    Raises:
        ValueError: an unknown model name, or an override that is not a contact setting.
    """
    if contact not in CONTACT_MODELS:
        raise ValueError(f"unknown contact model {contact!r}; choose from {list(CONTACT_MODELS)}")
    unknown = sorted(set(overrides) - set(CONTACT_KEYS))
    if unknown:
        raise ValueError(f"{unknown} are not contact settings; they are {list(CONTACT_KEYS)}")
    return {**CONTACT_MODELS[contact], **{key: value for key, value in overrides.items() if value is not None}}


def config_contact(task_config: dict) -> str:
    """The model a torch or native hexapod task config names (``LEGACY_CONTACT`` for a
    config without ``contact``); its explicit settings, if any, override it."""
    return task_config.get("contact", LEGACY_CONTACT)


def describe_contact(task_config: dict) -> str:
    """The contact model a torch or native hexapod task config runs, by name: the named
    model whose settings it resolves to (``"dart-pivoting"``), else its model with the
    settings that differ (``"coulomb with iterations 10"``)."""
    base = config_contact(task_config)
    settings = contact_settings(base, **{key: task_config[key] for key in CONTACT_KEYS if key in task_config})
    for name, model in CONTACT_MODELS.items():
        if model == settings:
            return name
    changed = ", ".join(f"{key} {settings[key]}" for key in CONTACT_KEYS if settings[key] != CONTACT_MODELS[base][key])
    return f"{base} with {changed}"
