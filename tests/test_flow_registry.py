"""The one registry of flow methods (pcaflow.flow.estimator.METHODS) and default options."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pcaflow.errors import ConfigError
from pcaflow.flow import estimator as E
from pcaflow.flow.experiments import ALL_METHODS

PAPER_ORDER = ("pca", "pca-weighted", "pca-levels", "plane", "plane-sg", "lk")


def test_names_in_the_papers_order_everywhere():
    assert tuple(E.METHODS) == PAPER_ORDER
    assert ALL_METHODS == PAPER_ORDER
    assert len(E.METHODS) == 6 and "lk" in E.METHODS and "nope" not in E.METHODS


def test_listing_methods_imports_no_baseline():
    code = ("import sys; from pcaflow.flow.estimator import METHODS; names = list(METHODS); "
            "print(any(m in sys.modules for m in "
            "('pcaflow.flow.lucas_kanade', 'pcaflow.flow.plane_fit')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("method", PAPER_ORDER)
def test_default_options_are_those_of_an_estimator_built_without_options(method):
    defaults = E.default_options(method)
    built = E.make_estimator(method, 16, 16).options()
    assert list(defaults) == list(built)            # the same components in the same order
    assert defaults == built
    assert list(E.option_components(method)) == list(built)
    assert issubclass(E.METHODS[method], E.FlowEstimator)
    assert E.METHODS[method].method == method


def test_unknown_method_names_the_choices():
    with pytest.raises(ConfigError, match="unknown flow method 'nope': expected one of pca, "
                                          "pca-weighted, pca-levels, plane, plane-sg, lk"):
        E.make_estimator("nope", 16, 16)
    with pytest.raises(ConfigError, match="unknown flow method"):
        E.default_options("nope")


def test_a_registered_method_is_listed_and_built():
    reg = E.MethodRegistry({"pca": E.__name__})
    reg.register(E.PcaFlow)

    class Custom(E.PcaFlow):
        method = "custom"

    reg.register(Custom)
    assert list(reg) == ["pca", "custom"] and reg["custom"] is Custom
    with pytest.raises(ValueError, match="no method name"):
        reg.register(type("Nameless", (E.FlowEstimator,), {}))
