"""A method is a value: the parts it is made of, not a name the engine compares strings against.

Every answer the engine gives is one ``Method``: where its prior comes from (none, the dataset's mean,
the top-k references' logits or their ground-truth pseudo-logits), how it is fused with the query (not at
all, the paper's Bayesian update in one of its two forms, or the product's calibrated fusion) and, for
the calibrated fusion, its trigger, weight rule, pooling and confidence step (``calibrated`` module
docstring). The engine dispatches on these fields only, so a variant is one more value.

``PRODUCT`` lists what the API offers. Research variants are made with ``dataclasses.replace`` of a
product method and added with ``register``; the service offers them only where its settings name the
module that registers them (``SIMPLACE_METHOD_MODULES``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from app.core.checks import CoreInputError

Prior = Literal["none", "dataset", "references", "gt"]
Fusion = Literal["none", "paper", "calibrated"]
Trigger = Literal["coverage", "correction"]
Rule = Literal["least", "both", "evidence", "typical", "typical-coverage", "relative", "look"]
Pooling = Literal["log-linear", "product"]
#: The rules that search a weight (and so may run the confidence step).
SEARCHING_RULES = ("least", "both", "typical", "typical-coverage", "relative", "look")
PaperForm = Literal["bayes", "paper-literal"]

#: References averaged into the template (the paper's k) and retrieved for the coverage statistics (l).
DEFAULT_K = 5
DEFAULT_L = 20
#: References within this distance of the query's GPS position are not used (metres; the same place).
DEFAULT_EXCLUSION_RADIUS_M = 100.0


@dataclass(frozen=True)
class Method:
    """One way to answer a query (module docstring)."""

    name: str
    description: str
    prior: Prior = "references"
    fusion: Fusion = "calibrated"
    #: The paper's update: ``"bayes"`` (Gaussian product corrected) or ``"paper-literal"`` (as printed).
    paper_form: PaperForm = "bayes"
    #: Calibrated fusion: which test decides that the prior is used (``calibrated`` steps 1-3 and 7).
    trigger: Trigger = "correction"
    #: Calibrated fusion: how the prior's weight is chosen (``calibrated`` steps 3 and 5).
    rule: Rule = "least"
    pooling: Pooling = "log-linear"
    #: Calibrated fusion: a query the trigger leaves is fused per pixel where it is less confident than
    #: every reference (``calibrated`` step 6; only with the rules that search a weight).
    confidence_step: bool = True
    #: Calibrated fusion: a query whose camera geometry is not the references' is moved by the network's own
    #: evidence only (the confidence step), never by the coverage tests (``engine.ReferenceDomain``).
    checks_domain: bool = True

    def __post_init__(self) -> None:
        if self.prior in ("none", "dataset") and self.fusion != "none":
            raise CoreInputError(f"method {self.name}: a {self.prior!r} prior is not fused with the query")
        if self.rule == "both" and self.trigger != "correction":
            raise CoreInputError(f"method {self.name}: rule 'both' needs the correction trigger")

    @property
    def uses_gt(self) -> bool:
        """Whether the prior is the references' ground truth (an index built with --gt-priors)."""
        return self.prior == "gt"

    @property
    def tests_confidence(self) -> bool:
        """Whether the confidence step can run (the calibrated rules that search a weight)."""
        return self.fusion == "calibrated" and self.confidence_step and self.rule in SEARCHING_RULES

    @property
    def triggers_on_correction(self) -> bool:
        return self.fusion == "calibrated" and self.trigger == "correction"


BASE = Method("base", "the segmentation network alone (argmax of the query's logits)", prior="none", fusion="none")
DATASET_AVERAGE = Method(
    "dataset-avg",
    "argmax of the mean logits over all references (query-independent prior)",
    prior="dataset",
    fusion="none",
)
PRIOR = Method(
    "prior", "similar place prior: argmax of the template (mean logits of the top-k references)", fusion="none"
)
PAPER = Method(
    "paper", "the paper's Prior+Query, Gaussian product corrected (METHOD.md, variant bayes)", fusion="paper"
)
PAPER_LITERAL = Method(
    "paper-literal",
    "the paper's Prior+Query formula as printed (for comparison only)",
    fusion="paper",
    paper_form="paper-literal",
)
DEFAULT = Method(
    "prior+query",
    "the product's fusion: where the prior corrects the query's class coverage more than it corrects a working "
    "segmentation's (the reference-calibrated correction test), the least prior weight whose fused answer passes "
    "the coverage test, log-linear pooling; where only the confidence test fires, a per-pixel weight from the "
    "network's own uncertainty (docs/METHOD.md)",
)
GT_PRIOR = Method(
    "gt-prior",
    "template from ground-truth pseudo-logits of the top-k references (index built with --gt-priors)",
    prior="gt",
    fusion="none",
)
GT_DEFAULT = Method("gt-prior+query", "the product's fusion with ground-truth pseudo-logit templates", prior="gt")

#: The methods the API offers: the baselines, the paper's two forms, the default and the GT priors.
PRODUCT: tuple[Method, ...] = (BASE, DATASET_AVERAGE, PRIOR, PAPER, PAPER_LITERAL, DEFAULT, GT_PRIOR, GT_DEFAULT)
DEFAULT_METHOD = DEFAULT.name

_REGISTRY: dict[str, Method] = {m.name: m for m in PRODUCT}


def register(method: Method) -> Method:
    """Add a method (a research variant) so that it can be asked for by name; returns it.

    Registering the same value twice is harmless; another method under a taken name is refused.
    """
    known = _REGISTRY.get(method.name)
    if known is not None and known != method:
        raise CoreInputError(f"a different method is already registered as {method.name!r}")
    _REGISTRY[method.name] = method
    return method


def get(name: str) -> Method:
    """The registered method of this name."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise CoreInputError(f"unknown method {name!r}; valid: {', '.join(_REGISTRY)}") from None


def product_names() -> tuple[str, ...]:
    return tuple(m.name for m in PRODUCT)
