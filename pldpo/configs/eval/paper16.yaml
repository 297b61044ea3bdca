# The paper's closed-loop suite: 16 routes over the 8 town families (two each),
# weather mix 4 night / 5 rain / 3 dense fog / 4 clear, a few hundred metres each through
# junctions with traffic lights and stop signs, on the world data generation uses
# (data_gen.sim.route_drive): traffic ahead and oncoming at town densities, cross traffic at
# junctions, pedestrians crossing as the ego approaches, parked cars.
# Mirrors pldpo.evaluation.closed_loop.EvalSuite / RouteConfig.
#   pldpo evaluate closed-loop --suite configs/eval/paper16.yaml --agent expert --repetitions 1 --out runs/eval/expert
#   (--agent noop | straight | ignore_hazards for the other references; --plot for route pictures)
name: paper16
repetitions: 3
dt: 0.05
policy_period_s: 0.5
blocked_time_s: 30.0
deviation_m: 10.0
timeout_min_speed: 1.0
bootstrap_resamples: 1000
bootstrap_seed: 0
routes:
  - name: r00-town01
    town: town01
    index: 100
    weather: night
    length_m: 300.0
    seed: 1000
  - name: r01-town01
    town: town01
    index: 101
    weather: rain
    length_m: 350.0
    seed: 1001
  - name: r02-town02
    town: town02
    index: 100
    weather: clear
    length_m: 250.0
    seed: 1002
  - name: r03-town02
    town: town02
    index: 101
    weather: fog
    length_m: 400.0
    seed: 1003
  - name: r04-town03
    town: town03
    index: 100
    weather: rain
    length_m: 300.0
    seed: 1004
  - name: r05-town03
    town: town03
    index: 101
    weather: night
    length_m: 350.0
    seed: 1005
  - name: r06-town04
    town: town04
    index: 100
    weather: clear
    length_m: 250.0
    seed: 1006
  - name: r07-town04
    town: town04
    index: 101
    weather: rain
    length_m: 400.0
    seed: 1007
  - name: r08-town05
    town: town05
    index: 100
    weather: fog
    length_m: 300.0
    seed: 1008
  - name: r09-town05
    town: town05
    index: 101
    weather: night
    length_m: 350.0
    seed: 1009
  - name: r10-town06
    town: town06
    index: 100
    weather: rain
    length_m: 250.0
    seed: 1010
  - name: r11-town06
    town: town06
    index: 101
    weather: clear
    length_m: 400.0
    seed: 1011
  - name: r12-town07
    town: town07
    index: 100
    weather: night
    length_m: 300.0
    seed: 1012
  - name: r13-town07
    town: town07
    index: 101
    weather: fog
    length_m: 350.0
    seed: 1013
  - name: r14-town10
    town: town10
    index: 100
    weather: rain
    length_m: 250.0
    seed: 1014
  - name: r15-town10
    town: town10
    index: 101
    weather: clear
    length_m: 400.0
    seed: 1015
