"""The `adi-prep` command: preprocessing of KITTI, synthetic and users' own inputs into HDF5 caches."""

from roadseg_cli.adi_prep_cmds import (
    align_check_cmd,
    bag_cmd,
    calib_cmd,
    cityscapes_cmd,
    export_png_cmd,
    inspect_cmd,
    kitti_cmd,
    match_road_cmd,
    poses_cmd,
    poses_fleet_cmd,
    rig_cmd,
    road_cmd,
    source_cmd,
    synth_cmd,
)
from roadseg_cli.options import command_group

main = command_group(
    "Turn KITTI raw drives and the KITTI road benchmark into 3MT-RoadSeg training caches.",
    [
        synth_cmd.synth,
        inspect_cmd.inspect,
        poses_cmd.poses,
        poses_fleet_cmd.poses_fleet,
        align_check_cmd.align_check,
        kitti_cmd.kitti,
        bag_cmd.bag,
        rig_cmd.rig,
        source_cmd.cache,
        source_cmd.sources,
        road_cmd.road,
        cityscapes_cmd.cityscapes,
        export_png_cmd.export_png,
        match_road_cmd.match_road,
        calib_cmd.calib,
    ],
)

if __name__ == "__main__":
    main()
