"""The SUMO co-simulation: Eclipse SUMO runs the traffic, a bridge plays its vehicles
against the Social Planner over the API (docs/sumo.md).

* ``install``   finds SUMO (the ``sumo`` extra) and loads libsumo or TraCI, or says in one
                line why not
* ``scenario``  the co-simulation's TOML: road, SUMO settings, vehicle types, demand or
                hand-placed vehicles, the CCC parameters
* ``network``   the road as plain XML turned into a SUMO network by ``netconvert``, the
                routes, the SUMO configuration
* ``bridge``    one run: SUMO stepped at Delta, every vehicle reporting over its stream,
                lane-change requests, references followed, tolls settled
* ``metrics``   what a run measured; ``outputs`` its files and figures; ``run`` the modes
                side by side (with the SP, with P fixed, LC2013 alone)

Nothing here imports the service: it is reached over the wire only, with the SDK.
"""
