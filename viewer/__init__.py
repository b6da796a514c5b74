"""The derivscope dashboard: Rerun blueprint, styles, and the `derivscope view` command."""
