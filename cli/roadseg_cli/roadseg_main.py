"""The `roadseg` command: build, train, evaluate, run and export 3MT-RoadSeg models."""

from roadseg_cli.options import command_group
from roadseg_cli.roadseg_cmds import (
    ablate_cmd,
    decode_cmd,
    eval_cmd,
    export_cmd,
    paper_cmd,
    predict_cmd,
    summary_cmd,
    train_cmd,
)

main = command_group(
    "Train and evaluate RGB + LiDAR multi-task road segmentation models on adi-prep caches.",
    [
        summary_cmd.summary,
        train_cmd.train,
        decode_cmd.decode_cache,
        eval_cmd.eval_,
        predict_cmd.predict,
        export_cmd.export,
        ablate_cmd.ablate,
        paper_cmd.paper,
    ],
)

if __name__ == "__main__":
    main()
