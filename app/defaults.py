"""The product's defaults that commands name before anything heavy is imported (``simplace --help`` stays
instant): the network and the descriptor of the default index. One home: the README's default index
(scripts/serve-default.sh), the container's (docker/compose.yaml) and `index build` all take them from here."""

from __future__ import annotations

#: The network of the default index (ESPNetv2 s2.0, Cityscapes' classes).
DEFAULT_SEGMENTER = "espnetv2-s2.0-cityscapes"
#: The product's descriptor: measured the better of the two with ESPNetv2 s2.0 on real dusk and on the wide
#: camera's own frames (docs/RESULTS.md); `index build --descriptor thumbnail` keeps the other.
DEFAULT_DESCRIPTOR = "encoder-grid"
#: How the ingestion gate takes its three tests (index_builder/ingest.py): ``separate``, each at ``alpha / 3``
#: (Bonferroni); ``joint``, one conformal Fisher test where the null's frames carry all three. Separate by
#: measurement: joint accepted fewer clear frames and more under conditions (TABLE.md, "The fifth gate").
GATE_TESTS = ("separate", "joint")
DEFAULT_GATE_TESTS = "separate"
#: The gate's test of the frame's look: ``quadratic``, the nine statistics' Mahalanobis distance (against a change
#: spread over them); ``both``, that and their largest single standardised deviation (against a change of one),
#: four tests in all (TABLE.md, "The sixth gate"). Both by the rule declared before their comparison on proposals
#: neither gate had judged (fewer condition frames accepted, night and snow within 0.5: TABLE.md, "The two gates
#: on fresh proposals"). Four tests at 0.05 / 4 need 80 values in the judging index; quadratic needs 60.
GATE_FRAME_TESTS = ("quadratic", "both")
DEFAULT_GATE_FRAME_TESTS = "both"
#: The ingestion gate's daylight test: a proposal with a GPS position and a capture time with a UTC offset is
#: refused (``sun_down``) where the sun's centre lay further below the horizon than this, in degrees of
#: geometric elevation: -0.833 is sunrise and sunset as almanacs define them (the upper limb on the horizon
#: under standard refraction). References are daytime frames (METHOD.md); dusk frames that pass every other
#: test are what night queries retrieve first (TABLE.md, "The sixth gate").
DEFAULT_MIN_SUN_ELEVATION_DEG = -0.833
#: ``index sheet``'s layout (index_builder/sheet.py): thumbnails per row, and the most on one sheet.
SHEET_COLUMNS = 10
SHEET_MAX_FRAMES = 400
#: The publish check of an ingested batch (app/evaluation/check.py, `index ingest --check-queries`): the conditions
#: its labelled frames are rendered in (the product's headline ones; fog and snow need `simplace[eval]`), their
#: severity, how far below the version serving now a condition's road IoU may fall, and how often a harming
#: batch is staged again without the references its worse-off frames retrieved before it is held.
DEFAULT_CHECK_CONDITIONS = ("none", "night", "fog", "snow", "rain")
DEFAULT_CHECK_SEVERITY = 3
DEFAULT_CHECK_TOLERANCE = 0.5
DEFAULT_CHECK_ROUNDS = 3
