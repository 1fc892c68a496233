"""What the layers' move (issue 25) keeps working: old import paths, old argument and attribute names, and switches
changed after construction, which save and load as they were set."""

from __future__ import annotations

import importlib
import json
import warnings
import zipfile
from pathlib import Path

import pytest
import torch as th
from conftest import TINY_POLICY_KWARGS, TinyMultimodalEnv, tiny_policy_kwargs

from sb3_mib import SAC, _moved
from sb3_mib.baselines import DBSAC
from sb3_mib.registry import make

DATA = Path(__file__).resolve().parent / "data"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("old", sorted(_moved.MOVED))
def test_every_old_module_path_serves_the_new_modules_names(old):
    module = importlib.import_module(old)
    homes = [importlib.import_module(home) for home in _moved.MOVED[old]]
    public = [name for home in homes for name in vars(home) if not name.startswith("_")]
    assert public and all(
        getattr(module, name) is getattr(next(h for h in homes if hasattr(h, name)), name) for name in public
    )
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        module.no_such_name  # noqa: B018


def test_the_yaml_callback_path_of_before_the_move_still_resolves():
    pytest.importorskip("rl_zoo3")
    from rl_zoo3.utils import get_callback_list

    from sb3_mib.experiments.callbacks import ProgressCSVCallback

    (callback,) = get_callback_list({"callback": ["sb3_mib.callbacks.ProgressCSVCallback"]})
    assert isinstance(callback, ProgressCSVCallback)


def test_the_registry_is_still_found_in_the_baselines():
    from sb3_mib.baselines.registry import contender_kwargs

    from sb3_mib import registry
    from sb3_mib.baselines import CONTENDERS
    from sb3_mib.baselines import make as old_make

    assert (CONTENDERS, old_make, contender_kwargs) == (registry.METHODS, registry.make, registry.contender_kwargs)


def test_old_argument_names_are_accepted_and_old_attributes_read():
    model = SAC("MIBPolicy", TinyMultimodalEnv(), mib_learning_rate=3e-4, policy_kwargs=TINY_POLICY_KWARGS, buffer_size=100)
    assert model.representation_learning_rate == model.mib_learning_rate == 3e-4
    assert model.mib_optimizer is model.representation_optimizer
    assert model.representation_optimizer.param_groups[0]["lr"] == 3e-4
    db = make("db_sac", TinyMultimodalEnv(), kl_weight=0.5, nce_weight=0.2, db_learning_rate=2e-4, buffer_size=100,
              policy_kwargs=tiny_policy_kwargs("db_sac"))  # fmt: skip
    assert isinstance(db, DBSAC) and (db.kl_coef, db.contrastive_coef, db.representation_learning_rate) == (0.5, 0.2, 2e-4)
    assert db.kl_weight == 0.5 and db.db_learning_rate == 2e-4
    with pytest.raises(TypeError, match="old name of 'kl_coef'"):
        make("db_sac", TinyMultimodalEnv(), kl_weight=0.5, kl_coef=0.1, policy_kwargs=tiny_policy_kwargs("db_sac"))
    with pytest.raises(AttributeError, match="no attribute 'no_such_setting'"):
        model.no_such_setting  # noqa: B018


def test_a_model_saved_under_the_old_rate_name_loads_it_under_the_new():
    path = DATA / "pre_engine_mib.zip"
    with zipfile.ZipFile(path) as archive:
        saved = json.loads(archive.read("data"))["mib_learning_rate"]
    loaded = SAC.load(path, env=TinyMultimodalEnv(), device="cpu")
    assert loaded.representation_learning_rate == saved and "mib_learning_rate" not in vars(loaded)


def tiny_mib(**kwargs) -> SAC:
    return make("mib", TinyMultimodalEnv(), learning_starts=32, batch_size=16, seed=0, initial_burst=False,
                buffer_size=200, policy_kwargs=tiny_policy_kwargs("mib"), **kwargs)  # fmt: skip


@pytest.mark.parametrize("actor_encoder", ["shared", "sac_ae"])
def test_switching_the_mib_loss_off_after_construction_saves_and_loads(tmp_path, actor_encoder):
    model = tiny_mib()
    model.policy_kwargs["actor_encoder"] = actor_encoder
    model._setup_model()
    model.learn(48)
    model.mib_loss = False  # Non-Loss from here on: the MIB optimizer goes at once
    assert model.representation_optimizer is None
    score_weight = model.policy.score_weight.detach().clone()
    model.learn(16, reset_num_timesteps=False)
    assert th.equal(model.policy.score_weight, score_weight)  # nothing trains W but the MIB loss
    model.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip", env=TinyMultimodalEnv())
    assert loaded.mib_loss is False and loaded.representation_optimizer is None
    assert all(
        th.equal(a, b) for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True)
    )
    loaded.learn(16)


def test_switching_the_mib_loss_on_after_construction_trains_it_and_saves_its_optimizer(tmp_path):
    model = tiny_mib(mib_loss=False)
    assert model.representation_optimizer is None
    model.mib_loss = True
    model.learn(48)
    assert "train/kl" in model.logger.name_to_value and model.representation_optimizer.state
    model.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip", env=TinyMultimodalEnv())
    assert loaded.mib_loss is True and loaded.representation_optimizer.state


def test_kl_coef_and_precision_set_after_construction_round_trip(tmp_path):
    model = tiny_mib()
    model.kl_coef = 3e-3
    with pytest.raises(ValueError, match="kl_coef"):
        model.kl_coef = -1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bf16 is emulated on most CPUs: it warns once, and runs
        model.precision = "bf16"
    assert (model.precision, model.requested_precision) == ("bf16", "bf16")
    with pytest.raises(ValueError, match="precision"):
        model.precision = "fp16"
    model.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip", env=TinyMultimodalEnv())
    assert (loaded.kl_coef, loaded.precision, loaded.requested_precision) == (3e-3, "bf16", "bf16")
    model._compiled_update = object()  # as if a compiled step had been traced in bf16
    model.precision = "fp32"
    assert model.precision == "fp32" and model._compiled_update is None  # traced again, in the new precision


def test_old_names_also_set_and_a_loads_new_name_wins_over_the_files_old_one(tmp_path):
    db = make("db_sac", TinyMultimodalEnv(), buffer_size=100, policy_kwargs=tiny_policy_kwargs("db_sac"))
    db.kl_weight = 0.7  # an old attribute name sets the new one
    assert db.kl_coef == 0.7 and "kl_weight" not in vars(db)
    loaded = SAC.load(DATA / "pre_engine_mib.zip", env=TinyMultimodalEnv(), device="cpu", representation_learning_rate=5e-4)
    assert loaded.representation_learning_rate == 5e-4  # the file holds mib_learning_rate; the keyword wins
    star: dict = {}
    exec("from sb3_mib.encoders import *", star)
    assert {"ConvEncoder", "modality_encoders", "MIBExtractor"} <= set(star)


def test_the_mib_loss_switched_on_by_load_and_a_repeated_switch_keeps_the_optimizer(tmp_path):
    model = tiny_mib(mib_loss=False)
    model.learn(48)
    model.save(tmp_path / "non_loss.zip")
    loaded = SAC.load(tmp_path / "non_loss.zip", env=TinyMultimodalEnv(), mib_loss=True)
    assert loaded.mib_loss and loaded.representation_optimizer is not None
    loaded.learn(48)  # a fresh buffer: 16 updates once it holds learning_starts steps
    optimizer = loaded.representation_optimizer
    loaded.mib_loss = True  # no change: the Adam keeps its moments
    assert loaded.representation_optimizer is optimizer and optimizer.state


def test_bf16_is_refused_at_once_for_a_policy_the_engine_does_not_train():
    model = SAC("MultiInputPolicy", TinyMultimodalEnv(size=36), buffer_size=100)  # NatureCNN's smallest image
    with pytest.raises(ValueError, match="does not train MultiInputPolicy"):
        model.precision = "bf16"
    assert model.precision == "fp32"


def test_mib_contrasts_the_first_copy_of_the_next_observations_whatever_k(monkeypatch):
    from sb3_mib.nn import losses

    shapes = []
    real = losses.bilinear_scores

    def recorded(queries, keys, weight):
        shapes.append((queries.shape[0], keys.shape[0]))
        return real(queries, keys, weight)

    monkeypatch.setattr(losses, "bilinear_scores", recorded)
    model = tiny_mib(target_augmentations=2, q_augmentations=2)
    model.learn(40)
    assert shapes and set(shapes) == {(16, 16)}  # B x B, not B x K*B
