"""Every command keeps JAX's compiled programs on disk (peeropt/_cli/compile_cache.py)."""

from __future__ import annotations

import jax

from peeropt._cli.main import main


def test_every_command_turns_the_persistent_compilation_cache_on(tmp_path, monkeypatch, capsys):
    suite_cache = jax.config.jax_compilation_cache_dir  # the suite's own (tests/conftest.py)
    min_time = jax.config.jax_persistent_cache_min_compile_time_secs
    cache = tmp_path / "cache"
    monkeypatch.setenv("PEEROPT_COMPILE_CACHE", str(cache))
    jax.config.update("jax_compilation_cache_dir", "")
    try:
        # A command that fails on its input still ran with the cache on (it is turned on before the command).
        assert main(["autofocus", str(tmp_path / "missing"), "--json", str(tmp_path / "af.json")]) == 2
        assert "missing" in capsys.readouterr().err
        assert jax.config.jax_compilation_cache_dir == str(cache) and cache.is_dir()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
        # "off" leaves JAX as it was; a cache JAX already has is kept.
        jax.config.update("jax_compilation_cache_dir", "")
        monkeypatch.setenv("PEEROPT_COMPILE_CACHE", "off")
        main(["autofocus", str(tmp_path / "missing")])
        assert jax.config.jax_compilation_cache_dir == ""
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        monkeypatch.setenv("PEEROPT_COMPILE_CACHE", str(cache))
        main(["autofocus", str(tmp_path / "missing")])
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "mine")
    finally:
        jax.config.update("jax_compilation_cache_dir", suite_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
