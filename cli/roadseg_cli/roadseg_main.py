"""The `roadseg` command: build, train, evaluate, run and export 3MT-RoadSeg models."""

import click

from roadseg_cli.roadseg_cmds import ablate_cmd, eval_cmd, export_cmd, paper_cmd, predict_cmd, summary_cmd, train_cmd


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="roadseg3mt")
def main() -> None:
    """Train and evaluate RGB + LiDAR multi-task road segmentation models on adi-prep caches."""


main.add_command(summary_cmd.summary)
main.add_command(train_cmd.train)
main.add_command(eval_cmd.eval_)
main.add_command(predict_cmd.predict)
main.add_command(export_cmd.export)
main.add_command(ablate_cmd.ablate)
main.add_command(paper_cmd.paper)

if __name__ == "__main__":
    main()
