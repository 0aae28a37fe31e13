"""The shim's delay and loss models: seeded, keyed by (seed, link, seq), counted."""

from __future__ import annotations

import numpy as np
import pytest

from network.shim import DelayModel, Link, LossModel, links_from_network


def test_draws_do_not_depend_on_arrival_order():
    a = Link("uplink", DelayModel(2.0, 5.0), LossModel("gilbert-elliott", p_gb=0.2, p_bg=0.3), 7, 0.01)
    b = Link("uplink", DelayModel(2.0, 5.0), LossModel("gilbert-elliott", p_gb=0.2, p_bg=0.3), 7, 0.01)
    forward = {s: a.judge(s, float(s), 10) for s in range(200)}
    backward = {s: b.judge(s, float(s), 10) for s in reversed(range(200))}
    assert forward == backward


def test_links_and_seeds_draw_independently():
    d = DelayModel(0.0, 10.0)
    up = [d.delay(1, "uplink", s) for s in range(50)]
    assert up != [d.delay(1, "downlink", s) for s in range(50)]
    assert up != [d.delay(2, "uplink", s) for s in range(50)]


def test_jitter_is_uniform_above_the_constant_delay():
    d = DelayModel(3.0, 4.0)
    x = np.array([d.delay(0, "uplink", s) for s in range(4000)])
    assert x.min() >= 3.0 and x.max() <= 7.0
    assert abs(x.mean() - 5.0) < 0.1


def test_per_message_delays_then_the_constant():
    d = DelayModel(1.0, 0.0, per_message_ms=(5.0, 0.0, 12.5))
    assert [d.delay(0, "downlink", s) for s in range(5)] == [5.0, 0.0, 12.5, 1.0, 1.0]


def test_bernoulli_loss_rate():
    loss = LossModel("bernoulli", p=0.3)
    lost = [loss.lost(4, "uplink", s) is not None for s in range(5000)]
    assert abs(np.mean(lost) - 0.3) < 0.02


def test_gilbert_elliott_losses_come_in_bursts_with_the_stationary_rate():
    loss = LossModel("gilbert-elliott", p_gb=0.05, p_bg=0.25, loss_good=0.0, loss_bad=1.0)
    lost = np.array([loss.lost(0, "downlink", s) is not None for s in range(20000)])
    assert abs(lost.mean() - 0.05 / 0.30) < 0.03  # stationary probability of the bad state
    # P(loss | previous lost) = 1 - p_bg in the Gilbert model, far above the marginal rate
    assert abs(lost[1:][lost[:-1]].mean() - 0.75) < 0.04


def test_delivery_time_is_send_time_plus_delay_in_steps_and_late_above_deadline():
    link = Link("uplink", DelayModel(25.0, deadline_ms=20.0), LossModel(), 0, 0.01)
    v = link.judge(0, 3.0, 100)
    assert v.delivered and v.vt_delivered == pytest.approx(5.5) and v.late


def test_counters_count_messages_and_bytes():
    link = Link("downlink", DelayModel(1.0), LossModel("bernoulli", p=0.5), 3, 0.01)
    verdicts = [link.judge(s, float(s), 100 + s) for s in range(100)]
    c = link.counters.as_dict()
    assert c["sent"] == 100 and c["delivered"] + c["dropped"] == 100
    assert c["dropped"] == sum(not v.delivered for v in verdicts)
    assert c["bytes"] == sum(100 + s for s in range(100))
    assert c["bytes_delivered"] == sum(100 + s for s, v in enumerate(verdicts) if v.delivered)
    assert c["late"] == c["delivered"]  # default deadline 0: any delay misses the instant


def test_network_table_flat_keys_apply_to_both_links_and_subtables_override():
    links = links_from_network({"delay_ms": 2.0, "loss": 0.1, "downlink": {"delay_ms": 7.0}}, 0, 0.01)
    assert links["uplink"].delay.delay_ms == 2.0 and links["downlink"].delay.delay_ms == 7.0
    assert links["uplink"].loss.kind == links["downlink"].loss.kind == "bernoulli"


@pytest.mark.parametrize("net", [{"delay_ms": -1.0}, {"loss": 1.5}, {"loss_model": "pareto"}, {"dealy_ms": 3}])
def test_bad_network_tables_are_refused_with_the_key_named(net):
    with pytest.raises(ValueError, match="network"):
        links_from_network(net, 0, 0.01)


def test_gilbert_elliott_from_its_mean_loss_rate_loses_that_share_in_bursts():
    # loss = 0.2 with mean bursts of 4: p_bg = 0.25, p_gb = 0.0625; the stationary rate is 0.2.
    links = links_from_network({"loss": 0.2, "loss_model": "gilbert-elliott"}, seed=1, sampling_period_s=0.01)
    lm = links["uplink"].loss
    lost = [lm.lost(1, "uplink", k) is not None for k in range(20000)]
    rate = sum(lost) / len(lost)
    # 20000 correlated draws: the rate's standard error is about 0.2*0.8*sqrt(8/20000) ~ 0.006.
    assert abs(rate - 0.2) < 0.03
    bursts = [len(b) for b in "".join("x" if v else "." for v in lost).split(".") if b]
    assert abs(sum(bursts) / len(bursts) - 4.0) < 0.5


def test_gilbert_elliott_without_a_rate_is_refused():
    with pytest.raises(ValueError, match="gilbert-elliott needs"):
        links_from_network({"loss_model": "gilbert-elliott"}, seed=0, sampling_period_s=0.01)
