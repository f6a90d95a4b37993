"""The fault model as data: the builder API, link resolution, partitions, and ``parse_network`` with its errors."""

from __future__ import annotations

import tomllib
from typing import Any

import pytest

from lftrack.scenarios import ScenarioError, network_spec, parse_network
from lftrack.transport.faults import (
    Bernoulli,
    Constant,
    Crash,
    FaultModel,
    GilbertElliott,
    LinkFaults,
    LinkRule,
    LogNormal,
    Normal,
    Partition,
    Uniform,
)

AGENTS = ["leader", "f1", "f2", "f3", "f4", "f5"]

EXAMPLE = """
seed = 7
[default]
delay = {kind = "constant", value = 0.01}
jitter = 0.002
loss = {kind = "bernoulli", p = 0.1}
duplicate = 0.0
[[link]]
src = "leader"
dst = "f1"
loss = {kind = "bernoulli", p = 0.3}
[[link]]
src = "*"
dst = "f2"
delay = {kind = "lognormal", median = 0.02, sigma = 0.5}
loss = {kind = "gilbert_elliott", p_gb = 0.05, p_bg = 0.5, loss_good = 0.0, loss_bad = 0.8}
[[partition]]
start = 20.0
end = 30.0
links = [["leader", "f1"]]
[[partition]]
start = 40.0
end = 45.0
groups = [["leader", "f1"], ["f2", "f3", "f4", "f5"]]
[[crash]]
agent = "f3"
at = 20.0
restart = 25.0
resume = false
[clock_offset]
f2 = 0.05
"""


def parse(spec: dict[str, Any]) -> FaultModel:
    return parse_network(spec, agents=AGENTS, source="test.toml")


def test_builder_api_and_link_resolution() -> None:
    model = FaultModel(default=LinkFaults(delay=Constant(0.05), loss=Bernoulli(0.1)),
                       links=(LinkRule("leader", "*", loss=Bernoulli(0.0)), LinkRule("*", "f1", jitter=0.01)))
    assert model.link("f2", "f3") == LinkFaults(delay=Constant(0.05), loss=Bernoulli(0.1))
    assert model.link("leader", "f1") == LinkFaults(delay=Constant(0.05), jitter=0.01, loss=Bernoulli(0.0))
    assert not model.is_none and FaultModel.none().is_none and FaultModel().default.clean


def test_the_documented_example_parses_and_round_trips() -> None:
    model = parse(tomllib.loads(EXAMPLE))
    assert model.seed == 7
    assert model.link("leader", "f1").loss == Bernoulli(0.3)
    assert model.link("f1", "f2") == LinkFaults(LogNormal(0.02, 0.5), 0.002, GilbertElliott(0.05, 0.5, 0.0, 0.8))
    assert model.link("f3", "f4") == LinkFaults(Constant(0.01), 0.002, Bernoulli(0.1))
    assert model.windows("f1", "leader") == ((20.0, 30.0),)  # links cut both ways by default
    assert model.windows("f1", "f2") == ((40.0, 45.0),)  # across the groups
    assert model.windows("f2", "f3") == ()
    assert model.crashes_of("f3") == (Crash("f3", 20.0, 25.0, False),)
    assert model.clock_offset("f2") == 0.05 and model.clock_offset("f1") == 0.0
    assert parse(network_spec(model)) == model


def test_bare_numbers_mean_constant_delay_and_bernoulli_loss() -> None:
    model = parse({"default": {"delay": 0.2, "loss": 0.1}})
    assert model.default == LinkFaults(delay=Constant(0.2), loss=Bernoulli(0.1))


def test_partitions_links_directed_and_groups() -> None:
    both = Partition(0, 1, links=(("leader", "f1"),))
    one = Partition(0, 1, links=(("leader", "f1"),), directed=True)
    star = Partition(0, 1, links=(("f3", "*"),))
    groups = Partition(0, 1, groups=(("leader", "f1"), ("f2",)))
    assert both.cuts("leader", "f1") and both.cuts("f1", "leader")
    assert one.cuts("leader", "f1") and not one.cuts("f1", "leader")
    assert star.cuts("f3", "f4") and star.cuts("f2", "f3") and not star.cuts("f2", "f4")
    assert groups.cuts("f1", "f2") and groups.cuts("f2", "leader") and not groups.cuts("f1", "leader")
    assert not groups.cuts("f1", "f5")  # f5 is in no group: its links stay


@pytest.mark.parametrize(("spec", "key"), [
    ({"defualt": {}}, "network.defualt"),
    ({"seed": -1}, "network.seed"),
    ({"seed": 1.5}, "network.seed"),
    ({"default": {"jitter": -0.1}}, "network.default.jitter"),
    ({"default": {"delay": {"kind": "gamma"}}}, "network.default.delay.kind"),
    ({"default": {"delay": {"kind": "uniform", "low": 0.2, "high": 0.1}}}, "network.default.delay"),
    ({"default": {"delay": {"kind": "normal", "mean": 0.1, "sd": 0.1}}}, "network.default.delay.sd"),
    ({"default": {"delay": "fast"}}, "network.default.delay"),
    ({"default": {"loss": {"kind": "bernoulli", "p": 1.5}}}, "network.default.loss"),
    ({"default": {"loss": {"kind": "gilbert_elliott", "p_gb": 0.1}}}, "network.default.loss.p_bg"),
    ({"default": {"duplicate": 2.0}}, "network.default"),
    ({"link": [{"src": "f9", "dst": "f1"}]}, "network.link[0].src"),
    ({"link": [{"src": "f1", "dst": "f2", "los": 0.1}]}, "network.link[0].los"),
    ({"link": {"src": "f1"}}, "network.link"),
    ({"partition": [{"start": 5.0, "end": 1.0, "links": [["f1", "f2"]]}]}, "network.partition[0].end"),
    ({"partition": [{"start": 1.0, "end": 2.0, "links": [["f1"]]}]}, "network.partition[0].links[0]"),
    ({"partition": [{"start": 1.0, "end": 2.0, "groups": [["f1", "f8"]]}]}, "network.partition[0].groups[0]"),
    ({"partition": [{"start": 1.0, "end": 2.0}]}, "network.partition[0].links"),
    ({"crash": [{"agent": "f7", "at": 1.0}]}, "network.crash[0].agent"),
    ({"crash": [{"agent": "f1", "at": 5.0, "restart": 2.0}]}, "network.crash[0].restart"),
    ({"crash": [{"agent": "f1", "at": 5.0, "resume": "yes"}]}, "network.crash[0].resume"),
    ({"crash": [{"agent": "f1", "at": 1.0}, {"agent": "f1", "at": 3.0}]}, "network.crash"),
    ({"clock_offset": {"f6": 0.1}}, "network.clock_offset.f6"),
])
def test_parse_network_errors_name_the_key(spec: dict[str, Any], key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse(spec)
    assert info.value.key == key, str(info.value)
    assert info.value.source == "test.toml" and key in str(info.value)


@pytest.mark.parametrize("make", [
    lambda: Constant(-0.1), lambda: Uniform(0.3, 0.1), lambda: Normal(0.1, -1.0), lambda: LogNormal(0.0, 1.0),
    lambda: Bernoulli(1.1), lambda: GilbertElliott(0.1, 1.2), lambda: LinkFaults(duplicate=-0.1),
    lambda: Partition(3.0, 2.0, links=(("f1", "f2"),)), lambda: Partition(0.0, 1.0),
    lambda: Crash("f1", 2.0, restart=1.0),
])
def test_the_builder_refuses_bad_values(make: Any) -> None:
    with pytest.raises(ValueError):
        make()


def test_gilbert_elliott_long_run_loss() -> None:
    assert GilbertElliott(0.05, 0.5, 0.0, 0.8).mean_loss == pytest.approx(0.8 * 0.05 / 0.55)
    assert Bernoulli(0.2).mean_loss == 0.2
