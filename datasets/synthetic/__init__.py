"""Procedural synthetic Argoverse-format data (``trajbench data synth``).

`generate` writes real dataset files (AV2 scenario parquet + map JSON, or AV1 CSVs + city map
files) that the official loaders read, so every pipeline runs on a fresh machine without
downloads. Output is deterministic: scene ``i`` of ``(seed, split)`` comes from
``np.random.default_rng([seed, split_code, i])`` whatever the number of workers, and two runs
give byte-identical files.

Generative model
----------------
Road network (`roads`). One of: a crossroads (45 %), a T-junction (25 %), a straight (15 %) or a
curved (15 %) two-way road, about 300 m across, randomly rotated and placed at a city-frame
offset of thousands of metres. Lanes are 3.2-3.8 m wide, 1-3 per direction, right-hand traffic;
arms may curve away from the junction; 25 % of AV2 networks have bike lanes. Roads are cut into
20-60 m pieces: each piece of each lane is a lane segment, consecutive pieces are
predecessor/successor, parallel lanes are left/right neighbours (the innermost lane's left
neighbour is the innermost opposite lane, as in the real maps). Marks: a yellow centre line
(mostly DOUBLE_SOLID_YELLOW), DASHED_WHITE between same-direction lanes (SOLID_WHITE on the
piece next to a junction, where lane changes are not allowed), SOLID_WHITE at the edge.
Junctions join inbound lanes to the outbound lanes of the other arms with Bezier connector
segments (is_intersection, turn LEFT / RIGHT / NONE): the inner lane turns left, the outer lane
turns right, all lanes may go straight (on multi-lane approaches the inner lane is sometimes
left-only). Junctions are signalised (60 %: two signal groups of opposite arms), all-way stops
(25 %) or uncontrolled; inbound lanes carry a stop line before the pedestrian crossing that
most arms have. Drivable areas are polygons (one per road, one for the junction box). Every
predecessor / successor / neighbour id exists in the same map; lanes just end where a road
leaves the map.

Road users (`population`, `routes`, `motion`). Vehicles (92 % cars, 4 % buses, 4 %
motorcyclists) and cyclists start on random lanes (some start outside the map and drive in
later) and follow routes through the lane graph; at a junction the branch is drawn uniformly
among the lane's successors, independently of everything the agent did before. Every lane
segment of at least 30 m beside a dashed line starts a lane change with probability 0.2 (at
most one per route: a smooth 22-38 m blend into the parallel lane). Longitudinal motion is
the Intelligent Driver Model, vectorised over agents: per-agent desired speeds (20 % change
mid-scenario, causing acceleration or braking), a curvature speed envelope (vehicles slow
before turns), car following on the current and next lane, red lights (with a dilemma-zone rule
when the light changes) and stop signs (stop, wait 1-3 s, go). Pedestrians walk along
sidewalks, cross at crossings (sometimes waiting at the kerb first) or stand; vehicles park on
shoulders; static objects (static, background, construction cones, riderless bicycles) stand
beside the road. A 3 s warm-up precedes the window. Objects whose footprints would ever overlap
are removed greedily.

Observation (`scenes`). The focal track is a vehicle inside the map during the whole window,
mined the way AV1 mined its sequences, for what it does (`scenes.maneuvers`, on the whole
window): a mode is drawn by weight among those some vehicle of the scene does: "turn" (70 %:
heading changes by more than 34 degrees in the future), "branch" (approaching a junction with
several branches, its branch drawn independently of its history), "speed" (stops, starts,
brakes or accelerates by 3 m/s), "lane_change", "dense" (5 other road users within 25 m) or
"cruise"; scenes whose best manoeuvre is a lane change or a speed change are kept with
probability 0.3 / 0.2, scenes with none 0.05 (the rest are redrawn). So constant velocity is
far from optimal: its minFDE6 on 256 synthetic AV1 val scenes (seed 0) is 4.06 m against
5.49 m on the 120 real AV1 samples (`trajbench eval --predictor constant_velocity`), and the
map matters. About 45 % of AV1 focal agents turn, 20 % change speed, 10 % change lanes.
The ego "AV" is a nearby
fully present vehicle. Other tracks are kept where they are in the map and within 60-110 m of
the ego (one contiguous run; 15 % shortened further, like occlusions), so some appear late or
vanish early.
AV2 categories: focal 3; fully observed tracks are scored (2, a few dynamic ones) or unscored
(1, including the ego); partial tracks of at least 10 steps are fragments (0). Measurement
noise is temporally correlated: positions (1.5-5 cm), headings (0.005-0.08 rad) and velocities
(0.12 m/s); velocities are the time derivative of the clean positions and headings the
direction of motion (path tangent when slow), both before noise.

Formats: see `av2_writer` (110 steps at 10 Hz, test split 50) and `av1_writer` (50 steps,
test 20, with about 3 ms timestamp jitter; city maps of 32 tiles shared by all splits).
"""

from trajbench.datasets.synthetic.generator import (
    AV1_SPEC,
    AV2_SPEC,
    FORMATS,
    SynthReport,
    draw_av1_scene,
    draw_av2_scene,
    generate,
    scene_rng,
    split_code,
    write_av1_maps,
)
from trajbench.datasets.synthetic.scenes import SceneSpec, SynthScene

__all__ = [
    "AV1_SPEC",
    "AV2_SPEC",
    "FORMATS",
    "SceneSpec",
    "SynthReport",
    "SynthScene",
    "draw_av1_scene",
    "draw_av2_scene",
    "generate",
    "scene_rng",
    "split_code",
    "write_av1_maps",
]
