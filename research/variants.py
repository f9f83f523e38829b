"""The ablations and earlier defaults of the product's fusion, as method values (docs/METHOD.md, NOTES.md).

Importing this module registers them, so the engine and the evaluation take their names; the service
offers them only with ``SIMPLACE_METHOD_MODULES=research.variants``. Table I's rows compare them with
the default (``benchmarks/accuracy/run_table.py``).
"""

from dataclasses import replace

from app.core.methods import DEFAULT, Method, register

BOTH_TESTS = replace(
    DEFAULT,
    name="prior+query-both-tests",
    description="the product's fusion with the least weight whose answer passes the correction test as well as the "
    "coverage test (a variant)",
    rule="both",
)
COVERAGE_TRIGGER = replace(
    DEFAULT,
    name="prior+query-coverage-trigger",
    description="the product's fusion with the coverage test as the trigger instead of the correction test (the "
    "previous default; ablation)",
    trigger="coverage",
)
COVERAGE_ONLY = replace(
    COVERAGE_TRIGGER,
    name="prior+query-coverage",
    description="the coverage test as the trigger and no confidence test (an earlier default; ablation)",
    confidence_step=False,
)
EVIDENCE = replace(
    COVERAGE_TRIGGER,
    name="prior+query-evidence",
    description="the product's fusion with the prior weight taken straight from the query's p-value (an earlier "
    "default; ablation)",
    rule="evidence",
)
PRODUCT_OF_EXPERTS = replace(
    EVIDENCE,
    name="prior+query-product",
    description="the evidence weight with the query at full weight (a product of experts; ablation)",
    pooling="product",
)
DOMAIN_BLIND = replace(
    DEFAULT,
    name="prior+query-domain-blind",
    description="the product's fusion with the coverage tests trusted on a query of another camera geometry too "
    "(the default before the reference-domain rule; ablation, NOTES.md section 14)",
    checks_domain=False,
)

TYPICAL = replace(
    DEFAULT,
    name="prior+query-typical",
    description="the product's fusion with the least weight whose answer's coverage deviation is no larger than "
    "the references' median one, not merely not significant (a candidate, NOTES.md section 17)",
    rule="typical",
)

TYPICAL_COVERAGE = replace(
    TYPICAL,
    name="prior+query-typical-coverage",
    description="candidate 17 only where the coverage test itself fails (a candidate, NOTES.md section 17)",
    rule="typical-coverage",
)

RELATIVE = replace(
    DEFAULT,
    name="prior+query-relative",
    description="the product's fusion, and where it leaves a frame as the network gave it, each union pixel pooled "
    "with the prior's weight H_q / (H_q + H_s) (a candidate, NOTES.md section 18)",
    rule="relative",
)

LOOK = replace(
    DEFAULT,
    name="prior+query-look",
    description="the product's fusion, and where it leaves a frame whose picture structure (its MSCN statistics) is "
    "unlike the references' at alpha, step 6's per-pixel answer (a candidate, NOTES.md section 19)",
    rule="look",
)

#: What ``SIMPLACE_METHOD_MODULES`` reads from this module.
METHODS: tuple[Method, ...] = tuple(
    register(m)
    for m in (
        BOTH_TESTS,
        COVERAGE_TRIGGER,
        COVERAGE_ONLY,
        EVIDENCE,
        PRODUCT_OF_EXPERTS,
        DOMAIN_BLIND,
        TYPICAL,
        TYPICAL_COVERAGE,
        RELATIVE,
        LOOK,
    )
)
