"""Sphinx configuration of the torchrl_sd documentation."""

import inspect
from importlib.metadata import version as _version

import torchrl_sd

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
# the report folders under results/ hold data and their own notes, not pages
exclude_patterns = ["_build", "results/*.md", "results/**/*.md"]

# Google-style docstrings (Args:, Keyword Args:, Returns:, Examples:)
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
# Document what the classes add (their own members and those of the sample-dropout mixin), not
# what they inherit from TorchRL and torch.
_LIBRARY_BASES = [
    "ClipPPOLoss",
    "PPOLoss",
    "KLPENPPOLoss",
    "MAPPOLoss",
    "IPPOLoss",
    "_MultiAgentPPOMixin",
    "GRPOLoss",
    "LossModule",
    "TensorDictModuleBase",
    "Module",
    "Transform",
    "TrainerHookBase",
    "EnvBase",
    "object",
]
autodoc_default_options = {
    "members": True,
    "show-inheritance": True,
    "inherited-members": ",".join(_LIBRARY_BASES),
    "exclude-members": "default_keys",
}

# $...$ and $$...$$ math in the Markdown pages, ::: fences for admonitions
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

html_theme = "alabaster"
html_theme_options = {
    "description": "Sample dropout for PPO, ESPO and TRPO as TorchRL components",
    "fixed_sidebar": True,
    "page_width": "1240px",  # room for the wide tables of the theory page
    "sidebar_width": "220px",
    "body_max_width": "none",
}
html_static_path = ["_static"]


def _class_signature(app, what, name, obj, options, signature, return_annotation):
    """Show a class's ``__init__`` signature.

    TorchRL's ``LossModule.__new__(cls, *args, **kwargs)`` would otherwise be shown for the losses.
    """
    if what != "class" or not getattr(obj, "__module__", "").startswith("torchrl_sd"):
        return None  # a class a module imports (collections.deque) keeps autodoc's own
    sig = inspect.signature(obj)
    params = [p.replace(annotation=inspect.Parameter.empty) for p in sig.parameters.values()]
    return str(sig.replace(parameters=params, return_annotation=inspect.Signature.empty)), None


def _resolve_top_level_name(app, env, node, contnode):
    """Resolve ``torchrl_sd.X`` (how the docstrings name things) to ``torchrl_sd.<module>.X``."""
    if node.get("refdomain") != "py":
        return None
    package, _, rest = node["reftarget"].partition(".")
    if package != "torchrl_sd" or not rest:
        return None
    name, _, member = rest.partition(".")
    module = getattr(getattr(torchrl_sd, name, None), "__module__", "torchrl_sd")
    if module == "torchrl_sd":
        return None
    target = ".".join(part for part in (module, name, member) if part)
    return env.get_domain("py").resolve_xref(
        env, node["refdoc"], app.builder, node["reftype"], target, node, contnode
    )


def setup(app):
    app.connect("autodoc-process-signature", _class_signature)
    app.connect("missing-reference", _resolve_top_level_name)
