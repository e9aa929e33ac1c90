"""Presets: each module has `get_config()`; `distinajax.config.load_preset(NAME)` loads one."""
