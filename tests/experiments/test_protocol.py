"""Protocol files: the six ch. 3 protocols validate with the thesis's design, and every kind of
bad file is refused with the file, the field and the reason."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest

from impep.experiments.protocol import (
    format_orientation,
    load_protocol,
    parse_orientation,
    parse_protocol,
    resolve_protocol_path,
    shipped_protocols,
)
from impep.models.errors import ConfigError, ProtocolError

THESIS_PROTOCOLS = ["exp1-aperture-coherence", "exp2-aperture-coherence", "exp3-plaid-coherence",
                    "prerun-ambiguity", "context-visual-on-auditory",
                    "context-auditory-on-visual"]


@pytest.mark.parametrize("name", THESIS_PROTOCOLS)
def test_shipped_protocols_validate(name):
    assert name in shipped_protocols()
    protocol = load_protocol(name)
    assert protocol.name == name
    assert protocol.timing.fixation_s == 1.0 and protocol.timing.stimulus_s == 30.0  # Fig. 3.3
    assert (protocol.response.key_a, protocol.response.key_b) == ("q", "p")
    assert protocol.instructions.text
    assert protocol.source_path is not None and protocol.source_text.startswith("#")


def test_thesis_designs():
    exp1, exp2 = load_protocol("exp1-aperture-coherence"), load_protocol("exp2-aperture-coherence")
    assert len(exp1.factors["orientation"].levels) == 8  # 8 orientation conditions (sec. 3.2.1)
    assert exp1.factors["visual_direction"].levels == ["left", "right", "up"]
    assert exp2.factors["visual_direction"].levels == ["left", "right", "up", "down"]
    assert {parse_orientation(o) for o in exp1.factors["orientation"].levels} == {
        (0, 0), (-23, 23), (-45, 45), (-68, 68), (-90, 90), (-23, 45), (-68, -45), (-45, -23)}
    exp3 = load_protocol("exp3-plaid-coherence")
    assert exp3.stimulus.visual.generator == "plaid"
    assert exp3.stimulus.visual.params["aperture_diameter_deg"] == 5.0  # 5 deg central region
    prerun = load_protocol("prerun-ambiguity")
    assert prerun.n_trials == 8  # 4 orientations x 2 context types
    assert prerun.total_duration_s / 60 == pytest.approx(4.13, abs=0.01)  # "about 4 mins"
    for name, report in (("context-visual-on-auditory", "audio_direction"),
                         ("context-auditory-on-visual", "visual_coherence")):
        context = load_protocol(name)
        assert context.response.report == report
        assert len(context.conditions) == 6  # 2 x 3 conditions
        assert (context.design.runs, context.design.blocks_per_run) == (2, 5)  # 5 + 5 sequences
        assert context.n_trials == 60
        assert context.n_trials * context.trial_duration_s / 60 == pytest.approx(31.0)  # 31 min
        assert context.depends_on.protocol == "prerun-ambiguity"
        assert context.depends_on.factor == "orientation"
        assert context.stimulus.audio.params["level_db_spl"] == 60.0
    auditory = load_protocol("context-visual-on-auditory")
    assert auditory.factors["visual_direction"].levels == ["left", "right", "none"]
    assert auditory.factors["audio_motion"].levels == ["alternating-lr", "alternating-rl"]
    assert auditory.response.meaning_a == "right-to-left auditory motion"  # Q (sec. 3.2.2)


def test_protocols_are_installed_as_package_data():
    folder = resources.files("impep.experiments.protocols")
    for name in THESIS_PROTOCOLS:
        assert (folder / f"{name}.toml").is_file()
    path = resolve_protocol_path("prerun-ambiguity")
    assert path.name == "prerun-ambiguity.toml"
    assert resolve_protocol_path(path) == path
    assert resolve_protocol_path("prerun-ambiguity.toml").name == "prerun-ambiguity.toml"
    with pytest.raises(ProtocolError, match="not a shipped protocol.*prerun-ambiguity"):
        resolve_protocol_path("no-such-experiment")


def test_orientation_levels():
    assert parse_orientation(" -68 / -45 ") == (-68.0, -45.0)
    assert format_orientation(-45, 45) == "-45/+45" and format_orientation(0, 0) == "0/0"
    assert format_orientation(-22.5, 10) == "-22.5/+10"
    for bad in ("45", "-45/+45/0", "a/b", "-91/0"):
        with pytest.raises(ConfigError):
            parse_orientation(bad)


def test_hash_ignores_formatting_and_differences_name_fields(tmp_path):
    text = resolve_protocol_path("prerun-ambiguity").read_text()
    a = parse_protocol(text, source="a.toml")
    b = parse_protocol("# another comment\n" + text.replace("seed = 20100322",
                                                           "seed   =   20100322"), source="b")
    assert a.canonical_hash() == b.canonical_hash()
    c = parse_protocol(text.replace("stimulus_s = 30.0", "stimulus_s = 20.0").replace(
        "expected_total_min = 4.0", "expected_total_min = 2.8"), source="c")
    assert c.canonical_hash() != a.canonical_hash()
    assert c.differences(a) == ["timing.expected_total_min", "timing.stimulus_s"]


PRERUN = resolve_protocol_path("prerun-ambiguity").read_text()
CONTEXT = resolve_protocol_path("context-visual-on-auditory").read_text()


def _edit(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


BAD = [
    # (name, base, old, new, field, reason)
    ("unknown-field", PRERUN, "[timing]\n", "[timing]\nfixation = 1.0\n", "timing.fixation",
     "unknown field (allowed: fixation_s"),
    ("misspelt-table", PRERUN, "[design]", "[desing]", "desing", "unknown field"),
    ("missing-field", PRERUN, 'title = "Pre-run: each subject\'s most ambiguous grating '
     'orientation"\n', "", "title", "required field is missing"),
    ("wrong-type", PRERUN, "runs = 1", 'runs = "one"', "design.runs", "valid integer"),
    ("unknown-factor", PRERUN, "[factors.visual_direction]", "[factors.contrast]",
     "factors.contrast", "unknown factor"),
    ("unknown-level", PRERUN, '"-68/+68"', '"-68/+99"', "factors.orientation.levels[2]",
     "unknown level '-68/+99'"),
    ("unknown-direction", PRERUN, 'levels = ["left", "right"]', 'levels = ["left", "diagonal"]',
     "factors.visual_direction.levels[1]", "unknown level 'diagonal'"),
    ("duplicate-level", PRERUN, 'levels = ["left", "right"]', 'levels = ["left", "left"]',
     "factors.visual_direction.levels", "unique"),
    ("negative-fixation", PRERUN, "fixation_s = 1.0", "fixation_s = -1.0", "timing.fixation_s",
     "greater than or equal to 0"),
    ("zero-stimulus", PRERUN, "stimulus_s = 30.0", "stimulus_s = 0.0", "timing.stimulus_s",
     "greater than 0"),
    ("impossible-total", PRERUN, "expected_total_min = 4.0", "expected_total_min = 30.0",
     "timing.expected_total_min", "impossible timing: 8 trials of 31 s plus rests last 4.1 min"),
    ("impossible-frame-rate", PRERUN, 'display = "thesis-crt"', 'display = "lcd-60hz"',
     "stimulus.display", "impossible timing"),
    ("unknown-display", PRERUN, 'display = "thesis-crt"', 'display = "my-monitor"',
     "stimulus.display", "unknown display preset 'my-monitor'"),
    ("unknown-grating-param", PRERUN, "spacing_deg = 6.5", "spacing = 6.5",
     "stimulus.visual.params.spacing",
     "not a parameter of impep.stimuli.gratings.ApertureArrayParams"),
    ("reserved-grating-param", PRERUN, "spacing_deg = 6.5", 'direction = "up"',
     "stimulus.visual.params.direction", "set per trial"),
    ("invalid-grating-value", PRERUN, "spacing_deg = 6.5", "spacing_deg = 2.0",
     "stimulus.visual.params", "spacing_deg"),
    ("undrawable-grating", PRERUN, "period_deg = 1.1", "period_deg = 0.0001",
     "stimulus.visual.params.period_deg", "two pixels at fixation"),
    ("same-keys", PRERUN, 'key_b = "p"', 'key_b = "q"', "response.key_b", "must differ"),
    ("unknown-key", PRERUN, 'key_a = "q"', 'key_a = "Esc"', "response.key_a", "unknown key"),
    ("report-without-visual", PRERUN, 'levels = ["left", "right"]', 'levels = ["left", "none"]',
     "factors.visual_direction.levels", "visual-coherence reports need a visual stimulus"),
    ("audio-without-stimulus", PRERUN, "[response]", '[fixed]\naudio_motion = "lr"\n\n[response]',
     "fixed.audio_motion", "needs [stimulus.audio]"),
    ("wrong-observer", CONTEXT, 'observer = "audio-visual-direction"',
     'observer = "bistable-coherence"', "simulation.observer", "visual coherence only"),
    ("unknown-dependency", CONTEXT, 'protocol = "prerun-ambiguity"', 'protocol = "pre-run"',
     "depends_on.protocol", "not a shipped protocol"),
    ("dependency-and-fixed", CONTEXT, "[response]", '[fixed]\norientation = "-45/+45"\n\n'
     "[response]", "depends_on.factor", "also set by factors/fixed"),
    ("sweep-too-long", CONTEXT, "segment_s = 5.0", "segment_s = 40.0",
     "stimulus.audio.params", "theta0"),
    ("unknown-audio-param", CONTEXT, "noise = \"white\"", "colour = \"white\"",
     "stimulus.audio.params.colour", "not a parameter of impep.stimuli.audio.PannedNoiseParams"),
    ("bad-task-label", PRERUN, 'task = "prerunambiguity"', 'task = "pre-run"', "task",
     "letters and digits"),
    ("toml-syntax", PRERUN, "runs = 1", "runs = = 1", "TOML syntax", "line"),
]


@pytest.mark.parametrize("name, base, old, new, field, reason", BAD, ids=[b[0] for b in BAD])
def test_bad_protocols_name_file_field_and_reason(tmp_path, name, base, old, new, field, reason):
    path = tmp_path / f"{name}.toml"
    path.write_text(_edit(base, old, new))
    with pytest.raises(ProtocolError) as info:
        load_protocol(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert f": {field}" in message or field in message.split(": ")[1], message
    assert reason in message, message


def test_a_protocol_cannot_depend_on_itself(tmp_path):
    path = tmp_path / "loop.toml"
    path.write_text(CONTEXT.replace('protocol = "prerun-ambiguity"', 'protocol = "loop"'))
    with pytest.raises(ProtocolError, match="depends_on.protocol: a protocol cannot depend on"):
        load_protocol(path)


def test_dependency_beside_the_protocol_file_is_found(tmp_path):
    (tmp_path / "my-prerun.toml").write_text(PRERUN.replace('name = "prerun-ambiguity"',
                                                            'name = "my-prerun"'))
    path = tmp_path / "ctx.toml"
    path.write_text(CONTEXT.replace('protocol = "prerun-ambiguity"', 'protocol = "my-prerun"'))
    assert load_protocol(path).depends_on.protocol == "my-prerun"


def test_protocol_files_are_data_not_code():
    root = Path(__file__).resolve().parents[2] / "protocols"
    for name in THESIS_PROTOCOLS:
        assert (root / f"{name}.toml").read_text().count("[factors.") >= 1


def test_protocol_kinds_are_listed_and_dispatched():
    from impep.experiments.protocol import PROTOCOL_KINDS, protocol_kind, shipped_protocols

    psychophysics = shipped_protocols(kind="psychophysics")
    assert "prerun-ambiguity" in psychophysics and "impep-session-1" not in psychophysics
    assert shipped_protocols(kind="free-viewing-vr") == ["free-viewing-vr"]
    assert [f"impep-session-{n}" for n in range(1, 6)] == \
        shipped_protocols(kind="active-perception")
    assert protocol_kind("exp1-aperture-coherence") == "psychophysics"
    with pytest.raises(ProtocolError, match="kind: this is a protocol of kind 'active-perc"):
        load_protocol("impep-session-1")
    with pytest.raises(ProtocolError, match="kind must be one of"):
        shipped_protocols(kind="nope")
    assert set(PROTOCOL_KINDS) == {"psychophysics", "free-viewing-vr", "active-perception"}
