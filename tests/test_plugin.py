"""A third-party plugin package, installed beside vidar, adds a backbone and a reranker with their configs."""

import os
import re
import subprocess
import sys
import zipfile

import pytest
import torch

from conftest import ROOT, TINY_DATA

PLUGIN = ROOT / "plugins" / "vidar-example-plugin"


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """The example plugin built as a wheel (as docs/plugins.md tells a user to) and installed from that wheel
    into its own folder, put on PYTHONPATH by the tests."""
    dist, site = tmp_path_factory.mktemp("plugin_dist"), tmp_path_factory.mktemp("plugin_site")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--wheel-dir", str(dist), str(PLUGIN)], check=True, capture_output=True, timeout=300)
    wheel = next(dist.glob("vidar_example_plugin-*.whl"))
    with zipfile.ZipFile(wheel) as archive:
        shipped = {name for name in archive.namelist() if name.endswith(".yaml")}
    configs = {str(p.relative_to(PLUGIN)) for p in PLUGIN.glob("vidar_example_plugin/conf/*/*.yaml")}
    assert configs and shipped == configs, f"the wheel ships {sorted(shipped)}, the package has {sorted(configs)}"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    return site


def test_the_plugin_guide_shows_the_example_plugins_own_files():
    """docs/plugins.md's pyproject and YAML blocks are the tested example's files, so they cannot drift."""
    guide = (ROOT / "docs" / "plugins.md").read_text()
    blocks = re.findall(r"```(?:toml|yaml)\n(.*?)```", guide, flags=re.S)
    assert (PLUGIN / "pyproject.toml").read_text() in blocks
    for block in blocks[1:]:
        first, _, body = block.partition("\n")
        assert first.startswith("# vidar_example_plugin/conf/"), first
        assert (PLUGIN / first[2:].strip()).read_text() == body


def with_plugin(site):
    return {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}


def test_installed_plugin_is_listed_with_its_distribution(run_cli, plugin_site):
    result = run_cli("list", env=with_plugin(plugin_site))
    assert result.returncode == 0, result.stderr
    rows = {line.split()[1]: line for line in result.stdout.splitlines()[1:]}
    assert "vidar-example-plugin" in rows["conv3d"] and "vidar-example-plugin" in rows["sharpness"]
    assert rows["so101"].split()[0] == "embodiment" and "vidar-example-plugin" in rows["so101"]
    assert rows["aloha_real"].split()[0] == "embodiment" and "vidar " in rows["aloha_real"]
    checked = run_cli("list", "--check", env=with_plugin(plugin_site))  # imports each and finds its shipped YAML
    assert checked.returncode == 0, checked.stdout + checked.stderr
    statuses = {line.split()[1]: line.split()[2] for line in checked.stdout.splitlines()[1:]}
    assert all(statuses[name] == "ok" for name in ("conv3d", "sharpness", "hold", "so101", "vidar", "tiny_dit"))


def test_a_plugin_robot_is_found_by_name_and_reads_a_dataset_as_itself(plugin_site, tmp_path):
    import lerobot_fixtures as F

    root = F.write_v3(tmp_path / "ds", [6], {"observation.images.front": (24, 32), "observation.images.wrist": (24, 32)},
                      fps=30, robot=F.Robot(6, robot_type="so101_follower"))
    code = ("import sys; from vidar.data.formats import open_episodes; from vidar.embodiment import get_embodiment; "
            "spec = get_embodiment('so101'); ep = open_episodes(sys.argv[1], embodiment='so101')[0]; "
            "print(spec.source, spec.control_hz, ep.embodiment().name, ep.read().action.shape, ep.read().present)")
    result = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True, timeout=120,
                            env={**os.environ, **with_plugin(plugin_site)})
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["vidar-example-plugin", "30.0", "so101", "(6,", "6)", "('front',", "'wrist')"]


def test_plugin_backbone_trains_one_step_with_its_own_yaml(run_cli, plugin_site, tmp_path):
    result = run_cli("train", *TINY_DATA, "backbone=conv3d", "target=video", "stage=[finetune]", "trainer.max_steps=1",
                     f"hydra.run.dir={tmp_path}", env=with_plugin(plugin_site))
    assert result.returncode == 0, result.stderr[-3000:]
    config = (tmp_path / "config.yaml").read_text()
    assert "name: conv3d" in config and "channels: 32" in config  # from the plugin's conf/backbone/conv3d.yaml
    assert (tmp_path / "video/finetune/weights.safetensors").is_file()


def test_plugin_reranker_prefers_the_sharp_video(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_site))
    from vidar import registry

    reranker = registry.create("reranker", "sharpness", frames=4)
    sharp = (torch.rand(1, 4, 3, 32, 32) > 0.5).float() * 2 - 1
    blurred = torch.nn.functional.avg_pool2d(sharp.flatten(0, 1), 5, 1, 2).view_as(sharp)
    from vidar.rerank import Candidates

    videos = torch.cat([blurred, sharp])
    assert reranker.select(Candidates(videos, videos[0, 0], "any task")) == 1


def test_a_third_party_policy_is_listed_and_evaluated_by_name(run_cli, plugin_site, tmp_path):
    listed = run_cli("list", "policy", env=with_plugin(plugin_site))
    assert listed.returncode == 0 and "vidar-example-plugin" in listed.stdout and "hold" in listed.stdout
    result = run_cli("eval", "policy=hold", "episodes=1", "max_steps=20", "camera_height=24", "camera_width=32", "video_episodes=0",
                     "progress=false", f"hydra.run.dir={tmp_path}", env=with_plugin(plugin_site))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "hold on transfer_cube/clean: success rate 0.00" in result.stdout


def test_a_plugin_episode_generator_makes_a_missing_source_and_an_unknown_kind_names_the_known_ones(plugin_site,
                                                                                                     tmp_path):
    code = ("import sys; from pathlib import Path; from vidar.data.sources import generate_source; "
            "from vidar.data.formats import open_episodes; root = Path(sys.argv[1]); "
            "generate_source(root, {'kind': 'so101_noise', 'episodes': 2, 'steps': 6}); "
            "eps = open_episodes(root); print(len(eps), eps[0].embodiment().name, eps[0].read().action.shape)")
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path / "noise")], capture_output=True, text=True,
                            timeout=120, env={**os.environ, **with_plugin(plugin_site)})
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["2", "so101", "(6,", "6)"]
    from vidar.data.sources import generate_source
    from vidar.errors import ConfigError

    with pytest.raises(ConfigError, match=r"generate.kind='nope' is not one of .*sim.*synthetic"):
        generate_source(tmp_path / "other", {"kind": "nope"})
