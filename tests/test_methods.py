"""Methods are values: what a method may be made of, and the registry that names them."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import replace

import pytest

from app.core import methods
from app.core.checks import CoreInputError
from app.core.methods import BASE, DATASET_AVERAGE, DEFAULT, PRIOR, PRODUCT, Method


@pytest.fixture()
def registry() -> Iterator[None]:
    """The registry as the product has it, restored after the test."""
    saved = dict(methods._REGISTRY)
    yield
    methods._REGISTRY.clear()
    methods._REGISTRY.update(saved)


@pytest.mark.parametrize("prior", ["none", "dataset"])
@pytest.mark.parametrize("fusion", ["paper", "calibrated"])
def test_a_prior_that_is_not_the_references_is_never_fused(prior: str, fusion: str) -> None:
    with pytest.raises(CoreInputError, match=f"method x: a '{prior}' prior is not fused with the query"):
        Method("x", "", prior=prior, fusion=fusion)  # type: ignore[arg-type]
    assert Method("x", "", prior=prior, fusion="none").fusion == "none"  # type: ignore[arg-type]
    for ok in ("references", "gt"):  # the references' priors are fused either way
        assert Method("x", "", prior=ok, fusion=fusion).prior == ok  # type: ignore[arg-type]


def test_rule_both_needs_the_correction_trigger() -> None:
    with pytest.raises(CoreInputError, match="method x: rule 'both' needs the correction trigger"):
        Method("x", "", rule="both", trigger="coverage")
    assert Method("x", "", rule="both", trigger="correction").rule == "both"
    assert Method("x", "", rule="least", trigger="coverage").trigger == "coverage"  # other rules take either


def test_the_registry_names_every_product_method_and_refuses_a_different_one_under_a_taken_name(
    registry: None,
) -> None:
    for m in PRODUCT:
        assert methods.get(m.name) is m
    assert methods.product_names() == tuple(m.name for m in PRODUCT)
    assert methods.register(DEFAULT) is DEFAULT  # the same value again is harmless
    with pytest.raises(CoreInputError, match=re.escape(f"a different method is already registered as {PRIOR.name!r}")):
        methods.register(replace(PRIOR, description="another"))
    assert methods.get(PRIOR.name) is PRIOR  # and the refused one did not replace it
    variant = replace(DEFAULT, name="prior+query-test-variant", pooling="product")
    assert methods.register(variant) is variant
    assert methods.get("prior+query-test-variant") == variant
    valid = ", ".join(methods._REGISTRY)  # the product's, any research variants imported, and this one
    assert valid.endswith("prior+query-test-variant") and valid.startswith(", ".join(m.name for m in PRODUCT))
    with pytest.raises(CoreInputError, match=re.escape(f"unknown method 'magic'; valid: {valid}")):
        methods.get("magic")


def test_what_each_product_method_is_made_of() -> None:
    """The properties the engine dispatches on (a slip here changes which answer a name gives)."""
    assert [m.uses_gt for m in PRODUCT] == [m.name.startswith("gt-") for m in PRODUCT]
    assert not BASE.tests_confidence and not DATASET_AVERAGE.tests_confidence and DEFAULT.tests_confidence
    assert not replace(DEFAULT, confidence_step=False).tests_confidence
    assert not replace(DEFAULT, rule="evidence").tests_confidence
    assert replace(DEFAULT, rule="both").tests_confidence
    assert DEFAULT.triggers_on_correction and not replace(DEFAULT, trigger="coverage").triggers_on_correction
    assert not PRIOR.triggers_on_correction  # not a calibrated fusion
