"""The plugin registry: listing without importing, lazy loading, clear errors, deduplication."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vidar import registry
from vidar.errors import ConfigError, PluginError


def fake_distribution(site: Path, name: str, entry_points: str, modules: dict[str, str] | None = None) -> None:
    """Write an installed-looking distribution (dist-info + modules) into a folder on sys.path."""
    info = site / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    for module, source in (modules or {}).items():
        (site / f"{module}.py").write_text(textwrap.dedent(source))


@pytest.fixture
def site(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_every_builtin_name_is_registered_through_vidars_own_metadata():
    assert registry.list_names("backbone") == ["hunyuan", "latent_dit", "tiny_dit", "wan22"]
    assert registry.list_names("idm") == ["midm", "resnet"]
    assert registry.list_names("reranker") == ["action", "clip", "consensus", "heuristic", "none", "progress", "random", "vlm"]
    assert registry.list_names("policy") == ["bc", "remote", "replay", "scripted", "vidar"]
    assert {e.distribution for kind in registry.GROUPS for e in registry.entries(kind).values()} == {"vidar"}
    assert registry.list_names("backbone", "t*") == ["tiny_dit"]


def test_listing_imports_no_plugin_code():
    code = (
        "import sys; from vidar import registry\n"
        "names = [registry.list_names(k) for k in registry.GROUPS]\n"
        "print(sorted(m for m in sys.modules if m.startswith(('vidar.backbones', 'vidar.idm', 'vidar.rerank', 'torch'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_unknown_name_lists_the_available_ones():
    with pytest.raises(PluginError) as info:
        registry.load("backbone", "nope")
    message = str(info.value)
    assert "unknown backbone 'nope'" in message and "tiny_dit" in message and "\n" not in message


def test_a_broken_plugin_breaks_only_itself_and_names_its_distribution(site):
    fake_distribution(site, "broken-vidar-plugin", """
        [vidar.backbones]
        broken_dit = broken_mod:Model
        """, {"broken_mod": "import a_module_that_does_not_exist\n"})
    assert "broken_dit" in registry.list_names("backbone")  # listing still works
    assert registry.load("backbone", "tiny_dit").__name__ == "TinyDiT"  # others still load
    with pytest.raises(PluginError) as info:
        registry.load("backbone", "broken_dit")
    message = str(info.value)
    assert "broken-vidar-plugin" in message and "a_module_that_does_not_exist" in message


def test_duplicate_entry_points_from_a_stale_install_are_listed_once(site):
    for copy in ("a", "b"):
        fake_distribution(site / copy, "twice-plugin", """
            [vidar.rerankers]
            twice = twice_mod:Reranker
            """)
        sys.path.insert(0, str(site / copy))
    try:
        assert registry.list_names("reranker").count("twice") == 1
    finally:
        for copy in ("a", "b"):
            sys.path.remove(str(site / copy))


def test_plugin_config_folders_are_found_by_convention_without_import(site):
    package = site / "confplug"
    (package / "conf" / "backbone").mkdir(parents=True)
    (package / "__init__.py").write_text("raise RuntimeError('must not be imported to find configs')\n")
    (package / "conf" / "backbone" / "confdit.yaml").write_text("name: confdit\n")
    fake_distribution(site, "confplug", """
        [vidar.backbones]
        confdit = confplug.model:Model
        """)
    assert package / "conf" in registry.config_dirs()


def test_unknown_plugin_kind_is_an_error():
    with pytest.raises(PluginError, match="unknown plugin kind"):
        registry.entries("scheduler")


def test_list_check_imports_each_plugin_and_reports_broken_ones(site, capsys):
    from vidar.commands.listing import list_command

    fake_distribution(site, "broken-vidar-plugin", """
        [vidar.idms]
        broken_idm = broken_idm_mod:Model
        """, {"broken_idm_mod": "raise RuntimeError('weights folder missing')\n"})
    assert list_command(["reranker", "--check"]) == 0  # every reranker loads
    capsys.readouterr()
    assert list_command(["idm", "reranker", "--check"]) == 1  # a broken plugin fails a plugin author's CI
    out, err = capsys.readouterr()
    rows = {line.split()[1]: line for line in out.splitlines()[1:]}
    assert " ok " in rows["resnet"] and " ok " in rows["midm"] and " ok " in rows["clip"] and " ok " in rows["vlm"]
    assert "broken:" in rows["broken_idm"] and "weights folder missing" in rows["broken_idm"]
    assert "1 plugin(s) failed to load: idm broken_idm" in err


def test_a_bug_inside_a_plugins_constructor_keeps_its_message_and_a_wrong_param_is_named(site):
    from omegaconf import OmegaConf

    from vidar.builders import create_plugin
    from vidar.rerank.base import Reranker

    fake_distribution(site, "buggy-vidar-plugin", """
        [vidar.rerankers]
        buggy = buggy_mod:Buggy
        """, {"buggy_mod": (
        "from vidar.rerank.base import Reranker\n"
        "class Base(Reranker):\n"
        "    def __init__(self, weight):\n"
        "        self.weight = weight\n"
        "    def rank(self, candidates):\n"
        "        raise NotImplementedError\n"
        "class Buggy(Base):\n"
        "    def __init__(self, scale: float = 1.0):\n"
        "        super().__init__()  # forgets `weight`: a TypeError that is the plugin's bug\n")})
    with pytest.raises(PluginError) as info:
        create_plugin("reranker", OmegaConf.create({"name": "buggy", "params": {"scale": 2.0}}), Reranker)
    message = str(info.value)
    assert "buggy-vidar-plugin" in message and "missing 1 required positional argument: 'weight'" in message
    assert "does not accept" not in message
    with pytest.raises(ConfigError, match=r"reranker 'buggy' does not accept its params \['colour'\]"):
        create_plugin("reranker", OmegaConf.create({"name": "buggy", "params": {"colour": 1}}), Reranker)


def test_list_check_breaks_a_plugin_whose_package_ships_no_config(monkeypatch):
    from vidar import registry
    from vidar.commands.listing import status

    shipped = registry.get_entry("reranker", "heuristic")
    assert status(shipped, check=True) == "ok" and registry.shipped_config(shipped).name == "heuristic.yaml"
    bare = registry.Entry("reranker", "no_yaml", "vidar.rerank.heuristic:HeuristicReranker", "someones-plugin", "1.0")
    monkeypatch.setattr(registry, "load", lambda kind, name: object())  # it imports fine; only its YAML is missing
    assert registry.shipped_config(bare) is None and status(bare, check=True).startswith("broken: ships no conf/reranker/no_yaml.yaml inside package vidar")
    robot = registry.get_entry("embodiment", "aloha")
    assert status(robot, check=True) == "ok"  # embodiments need no config file
