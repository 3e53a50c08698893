"""A MuJoCo closed-loop grasping benchmark of the paper's three scene types (docs/sim.md).

Layering: ``sim`` uses ``runtime`` and ``data`` (and ``labels``, ``atomic``, ``viz``, and
``defaults`` to read a workdir's ``config.json``); nothing upstream imports it. MuJoCo is an
optional dependency (the ``[sim]`` extra), imported through :mod:`mtgrasp_jax.sim.gl`, which
turns a missing package or GL library into one sentence.

Modules, one job each:

* :mod:`.objects`: object classes (shapes, sizes, masses);
* :mod:`.world`: the MuJoCo model (table, camera, gripper, objects) and its state;
* :mod:`.camera`: the fixed RGB-D camera, projection and rendering;
* :mod:`.relations`: support relations from the settled contacts;
* :mod:`.scenes`: the seeded generator of the three scene types;
* :mod:`.annotate`: ground truth of a rendered scene (boxes, grasp rectangles, relations);
* :mod:`.gripper`: the parallel-jaw gripper executing a runtime ``RobotGrasp``;
* :mod:`.cli`: the command lines' argument checks (bounds, output paths);
* :mod:`.perception`: detections from the simulator (ground truth) or an exported model;
* :mod:`.episode`: one closed-loop episode (observe, plan, grasp, until the target is held);
* :mod:`.dataset`: training scenes written in the VMRD layout (a CLI);
* :mod:`.benchmark`: the benchmark's CLI and its Table III.
"""
