"""The simulated population the learned response model is scored against."""

import numpy as np
import pytest

from sim.population import (
    TICKS_PER_MANEUVER,
    draw_population,
    population_prior,
    simulate_driver,
)


def test_the_population_has_its_share_of_stubborn_drivers() -> None:
    drivers = draw_population(50, stubborn_share=0.2, seed=3)
    assert sum(d.stubborn for d in drivers) == 10
    assert all(d.w_c == d.w_i == 0.05 for d in drivers if d.stubborn)
    assert all(0.2 <= d.w_c <= 0.8 for d in drivers if not d.stubborn)
    prior = population_prior(drivers)
    assert prior.w_c == pytest.approx(np.mean([d.w_c for d in drivers]))
    with pytest.raises(ValueError):
        draw_population(5, stubborn_share=1.5, seed=3)


def test_drivers_comply_at_their_true_rate_and_trips_start_afresh() -> None:
    driver = draw_population(5, stubborn_share=0.2, seed=3)[0]
    history = simulate_driver(driver, maneuvers=40, maneuvers_per_trip=2, seed=9)
    truth = np.concatenate([m.true_probability for m in history])
    done = np.concatenate([m.evidence.compliance for m in history])
    assert len(done) == 40 * TICKS_PER_MANEUVER
    assert abs(done.mean() - truth.mean()) < 0.05
    # a trip's second maneuver carries c_i on; the next trip starts at c_i(0) = 0
    assert history[1].evidence.individual_cost[0] > 0
    assert history[2].evidence.individual_cost[0] == 0.0
    # eq. 2: c_i climbs while the driver does not comply
    c = history[0].evidence.individual_cost
    assert all(b >= a for a, b in zip(c, c[1:], strict=False))
