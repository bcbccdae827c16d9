"""Sphinx configuration of the torchrl_sd documentation."""

from importlib.metadata import version as _version

project = "torchrl_sd"
author = "torchrl_sd developers"
copyright = "torchrl_sd developers"
release = _version("torchrl_sd")
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_parser",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build"]

# Google-style docstrings (Args:, Keyword Args:, Returns:, Examples:)
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}

# $...$ and $$...$$ math in the Markdown pages, ::: fences for admonitions
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

html_theme = "alabaster"
html_theme_options = {
    "description": "Sample dropout for PPO, ESPO and TRPO as TorchRL components",
    "fixed_sidebar": True,
}
html_static_path: list[str] = []
