"""The simulator, layered road -> town -> vehicle and traffic -> expert -> scenario -> world.

``road`` (ego-frame path pieces), ``towns`` (town families and routes), ``lights`` (the light
cycle), ``conflict`` (the one notion of conflict), ``scene_batch`` (a batch of scenes as arrays),
``simulator`` (bicycle ego, IDM traffic, stepping), ``expert`` (the rule-based planner; its speed
profile compiled in ``plan_speed``), ``scenario`` (drive starts per scene type, snapshots, classification), ``world`` (the world
data generation and the closed loop both step), ``route_drive`` (closed-loop runs along routes).
"""
