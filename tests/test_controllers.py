"""The one table of controllers: what the trainer, the CLI and the figures read from it."""

import pytest

from jaxplatoon import cli, cli_options, controllers
from jaxplatoon.figures import LABELS
from jaxplatoon.ppo.config import TrainConfig


def test_the_table_decides_training_layer_estimator_and_labels():
    table = controllers.CONTROLLERS
    assert controllers.LEARNING_CONTROLLERS == tuple(n for n, c in table.items() if c.trained)
    assert set(controllers.BUILTIN) == {
        n for n, c in table.items() if not c.trained and c.shields is None
    }
    # a shield shields a trained actor and has a layer; it is not trained itself
    for name, of in controllers.SHIELDS.items():
        assert table[of].trained and table[name].layer and not table[name].trained
        assert TrainConfig(controller=of).shield().controller == name
    for name in controllers.LEARNING_CONTROLLERS:
        cfg = TrainConfig(controller=name)
        assert cfg.has_layer == table[name].layer
        assert cfg.estimator_kind == table[name].estimator
    assert LABELS == {n: c.label for n, c in table.items()}
    assert cli_options.CHOICES["controller"] == controllers.LEARNING_CONTROLLERS
    with pytest.raises(ValueError, match="controller must be one of"):
        controllers.make("nonexistent")


def test_cli_options_are_the_config_fields():
    fields = set(TrainConfig.__dataclass_fields__)
    assert set(cli_options.CONFIG_OPTIONS) <= fields
    args = cli.build_parser().parse_args(
        ["train", "--num-envs", "8", "--qp", "exact", "--nominal-alphas", "3", "3", "3"]
    )
    cfg = cli._config(args)
    assert (cfg.num_envs, cfg.qp_method, cfg.nominal_alphas) == (8, "exact", (3.0, 3.0, 3.0))
    assert cfg.num_steps == TrainConfig().num_steps  # not given: the preset's
