"""``relato replay BAG``: a bag through the live registration node over DDS, recorded and scored.

Lab tooling on top of the node package (relato_ros is imported here, never the other way):

* ``run``: :func:`replay` (start the node, play the bag, record; steps 1-5 below);
* ``node_process``: the installed ``registration_node``, its command line, its overrides checked;
* ``recorder``: the replay's own rclpy node (publisher of the clouds, raw subscriptions);
* ``bag``: the input bag read, the output bag's timeline and metadata;
* ``map``: the map of the run (PLY, PNG);
* ``baseline``: KISS-ICP on the same scans (``--compare-kiss``);
* ``cli``: the ``relato replay`` command (step 6: the scores).

What it does, in order:

1. Starts ``registration_node`` as a user would: the executable of the colcon install
   (``<prefix of relato_ros>/lib/relato_ros/registration_node``, found through the ament
   index), in its own process, with ``-p node.reliable_qos:=true``, the node's ``points``
   remapped to the bag's cloud topic, ``-p node.diagnostics_period:=0.2`` (its counters say
   when a scan was consumed without odometry) and every ``--param k:=v`` given. Its log goes
   to ``OUT/node.log``.
2. Waits until the node is up (its ``/diagnostics`` arrive and it subscribed to the clouds).
3. Publishes the bag's PointCloud2 messages (the serialized bytes as recorded) over DDS:
   ``--rate recorded`` at the stamps' pace (``--speed`` times), never waiting: the node drops
   what it cannot keep up with and the drops are reported (the node's own counters, and
   ``not_received_by_node``: scans its DDS reader replaced before it took them);
   ``--rate fast``: the next scan
   goes out once the node answered the previous one (its odometry arrived, or its diagnostics
   counted the scan as skipped / failed / dropped), or after ``--timeout`` seconds, which is
   counted and reported. Nothing is dropped silently.
   The input's ``/tf_static`` (the mounting) is published to the node first, latched
   (transient local), as a robot's ``robot_state_publisher`` would.
4. Records what the node publishes (``/odom``, ``/tf``, ``/relative_transform``,
   ``/diagnostics``) into ``OUT/bag`` (rosbags; ``--storage sqlite3`` or ``mcap``), with copies
   of the input's ``/ground_truth`` and ``/tf_static`` and, with ``--compare-kiss``, KISS-ICP's
   odometry on ``/kiss_icp/odom``, so that ``relato score OUT/bag`` re-scores it alone. MCAP
   also records the clouds (``/points`` as published, in the sensor frame): Foxglove opens
   ``OUT/bag/bag.mcap`` as is (ros2msg schemas, cdr) and shows the clouds in ``odom``
   through ``/tf`` + ``/tf_static``. One timeline: each message at its header stamp (the
   scans'), ``/diagnostics`` at its arrival mapped onto the scans' stamps.
5. Writes the map: the registered scans accumulated into one voxel-downsampled cloud,
   ``OUT/map.ply`` and the top view ``OUT/map.png`` (``map``).
6. Scores (``relato_lab.scoring``): prints a table, writes ``OUT/score.json`` and the
   top view ``OUT/trajectory.png`` (``cli``).

The latency reported is publish -> odometry arrival in this process (DDS transport of the
cloud, conversion, registration, publication). KISS-ICP runs in this process on the same
scans read from the bag, deskewing them with their per-point times where the clouds carry them
(``baseline``); its "latency" is its compute time per scan.

Example::

    relato replay /tmp/seq00_bag --rate fast --out /tmp/seq00_run --compare-kiss
"""

from relato_lab.replay.bag import STORAGES
from relato_lab.replay.baseline import run_kiss_icp
from relato_lab.replay.node_process import ReplayError, check_node_params, find_node_executable
from relato_lab.replay.recorder import DONE_COUNTERS
from relato_lab.replay.run import ReplayResult, replay

__all__ = [
    'DONE_COUNTERS',
    'STORAGES',
    'ReplayError',
    'ReplayResult',
    'check_node_params',
    'find_node_executable',
    'replay',
    'run_kiss_icp',
]
