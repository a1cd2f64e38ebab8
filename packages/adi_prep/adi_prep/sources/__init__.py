"""Input sources: every input (a KITTI raw drive, a rig folder, a ROS bag ...) as neutral records behind one
protocol (``protocol.Source`` and its ``FrameReader``), found by name or by detection in a registry.

Modules: ``record`` (CameraRecord, FrameRef, GivenPoses, InsSolution, ImuGnss, NavigationRecords), ``protocol``,
``registry`` (SourceKind, register_source, open_source), ``poses`` (scan_poses: the navigation records -> poses at
the scan times), and one module per kind (``kitti_raw``; ``kitti_road``: a road benchmark split as a set of
independent frames, record.FrameSet; ``rig``; ``bag``). Import names from the module that defines them.
"""
