"""Sphinx configuration of the torchrl_aui site.

Build it (warnings are errors, broken cross-references included)::

    pip install -e ".[docs]"
    sphinx-build -W --keep-going -n -b html docs docs/_build/html

The pages are the markdown files of ``docs/`` (MyST), so they read the same on
GitHub; the API reference (``docs/api/``) is generated from the docstrings by
autodoc and napoleon. The build is offline: no intersphinx.
"""
from __future__ import annotations

import dataclasses
import inspect
import os
import re
import sys
from pathlib import Path

from docutils import nodes
from sphinx import addnodes
from sphinx.pycode import ModuleAnalyzer, PycodeError
from sphinx.util import inspect as sphinx_inspect
from sphinx.transforms.post_transforms import SphinxPostTransform

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))  # the package itself, installed or not
os.environ.setdefault("MUJOCO_GL", "egl")

import torchrl_aui  # noqa: E402

project = "torchrl_aui"
author = "torchrl_aui contributors"
copyright = "torchrl_aui contributors"
release = version = torchrl_aui.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon"]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
templates_path: list[str] = []

# ------------------------------------------------------------------ MyST
# CommonMark plus GitHub's tables, nothing GitHub would render differently
myst_heading_anchors = 4  # [text](page.md#a-heading) links, as GitHub renders them

# ---------------------------------------------------------------- autodoc
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autodoc_inherit_docstrings = False  # torch/tensordict base-class docstrings are not ours
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_attr_annotations = True

# --------------------------------------------------------- cross-references
# Every reference must resolve (-n). The objects of the packages the library
# builds on live in those projects' inventories, which an offline build
# cannot fetch (no intersphinx): references to them, nearly all from type
# hints in signatures (tensordict.TensorDictBase, torchrl.envs.EnvBase,
# os.PathLike, pathlib.Path...), are the only ones let through.
nitpicky = True
_EXTERNAL = ("torch", "torchrl", "tensordict", "numpy", "matplotlib", "gymnasium",  # third-party
             "os", "pathlib", "argparse", "collections")  # standard library
nitpick_ignore_regex = [(r"py:.*", rf"(?:{'|'.join(_EXTERNAL)})(?:\..+)?")]

# -------------------------------------------------------------------- HTML
html_theme = "furo"
html_title = f"torchrl_aui {release}"
html_static_path: list[str] = []
html_show_sourcelink = True


# ----------------------------------------------------------- local hooks
class FolderLinks(SphinxPostTransform):
    """Markdown links to a folder of the repository (``[episodes](results/exp2_cartpole/)``).

    GitHub shows a folder's listing; the site has none, and MyST would call
    the link broken. Such a link becomes its text, followed by the folder's
    repository path unless the text already names it. Links to files need no
    help: MyST links a page of the site and makes any other file (``*.csv``,
    ``../README.md``, ``../examples/exp1.py``) a download. Runs just before
    MyST's resolver (priority 9); a link to a missing path is still an error.
    """

    default_priority = 8

    def run(self, **kwargs) -> None:
        for node in list(self.document.findall(addnodes.pending_xref)):
            if node.get("reftype") != "myst" or node.get("refdomain") not in (None, ""):
                continue
            target = node.get("reftarget", "").split("#", 1)[0]
            if not target or "://" in target:
                continue
            doc_dir = (DOCS / self.env.doc2path(node.get("refdoc", self.env.docname), False)).parent
            path = (doc_dir / target).resolve()
            if not path.is_dir() or not path.is_relative_to(ROOT):
                continue
            shown = path.relative_to(ROOT).as_posix() + "/"
            text = node.astext().strip("`/ ")
            new = nodes.inline("", "", *[child.deepcopy() for child in node.children])
            if not (text and shown.rstrip("/").endswith(text)):
                new += [nodes.Text(" ("), nodes.literal(text=shown), nodes.Text(")")]
            node.replace_self(new)


def _title_generated_table(app, docname, source):
    """Gives the generated result tables (``results/*/table.md``...) a title in the site only.

    Those files are written by the experiments as a bare markdown table; a
    page needs a title for the toctree and the browser, so one naming the
    file is prepended to what Sphinx reads (the file itself is not changed).
    """
    if docname.startswith("results/") and not re.match(r"\s*#\s", source[0]):
        source[0] = f"# `{docname}.md`\n\n" + source[0]


def _data_docstring(app, what, name, obj, options, lines):
    """The docstring of a constant a package re-exports (``torchrl_aui.gates.GATES``).

    autodoc reads a constant's docstring (the string literal after it) from
    the module it is documented in; for a name a package imports from a
    submodule that finds nothing, and autodoc falls back to the docstring of
    the value's type (``dict``'s). Use the docstring in the submodule that
    defines it instead, or none.
    """
    if what != "data":
        return
    modname, _, attr = name.rpartition(".")
    found = None
    for sub, module in sorted(sys.modules.items()):
        if module is None or not sub.startswith(modname + ".") or getattr(module, attr, None) is not obj:
            continue
        try:
            docs = ModuleAnalyzer.for_module(sub).find_attr_docs()
        except PycodeError:
            continue
        if ("", attr) in docs:
            found = list(docs[("", attr)])
            break
    own = ModuleAnalyzer.for_module(modname).find_attr_docs() if modname in sys.modules else {}
    if ("", attr) in own:
        return
    lines[:] = [line for line in (found or []) if line is not None]
    while lines and not lines[-1].strip():
        lines.pop()


def _python_object(path: str):
    """The object ``path`` (``pkg.module.Class.attr``) names, importing nothing new; None if there is none."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        module = sys.modules.get(".".join(parts[:i]))
        if module is None:
            continue
        obj = module
        for attr in parts[i:]:
            obj = inspect.getattr_static(obj, attr, None) if isinstance(obj, type) else getattr(obj, attr, None)
            if obj is None:
                return None
        return obj
    return None


def _documented(env) -> dict[int, list[tuple[object, str]]]:
    """``id(object) -> [(object, documented name)]`` over every object of the Python domain."""
    cache = getattr(env, "_aui_documented", None)
    if cache is None or cache[0] != len(env.get_domain("py").objects):
        table: dict[int, list[tuple[object, str]]] = {}
        for fullname in env.get_domain("py").objects:
            obj = _python_object(fullname)
            if obj is not None:
                table.setdefault(id(obj), []).append((obj, fullname))
        cache = (len(env.get_domain("py").objects), table)
        env._aui_documented = cache
    return cache[1]


def _resolve_like_python(app, env, node, contnode):
    """Resolves a docstring's reference the way Python resolves the name in the docstring's module.

    A docstring names things as its own module sees them (``:func:`run_exp1```
    in ``experiments/exp1.py``, ``:data:`METRICS``` in ``training/hooks.py``),
    while the reference documents them where users import them from
    (``torchrl_aui.experiments.run_exp1``). When the Python domain finds no
    target, look the name up from the object whose docstring holds the
    reference (its class, then its module, as Python would) and, if that
    object is documented under another name ending in the same name, link
    there. A name Python finds but that has no entry because there is
    nothing to document (a constant or a function without a docstring, an
    instance attribute set in ``__init__``) is shown unlinked. A name Python
    does not find, or a documented object without an entry (add it to
    ``docs/api/``), stays a broken reference.
    """
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "").lstrip(".~")
    match = re.search(r":docstring of ([\w.]+)$", node.source or "")
    scopes = []
    if match:
        owner = match.group(1).split(".")
        scopes = [".".join(owner[:i]) for i in range(len(owner), 0, -1)]
    last = target.rpartition(".")[2]
    for scope in [*scopes, ""]:
        obj = _python_object(f"{scope}.{target}" if scope else target)
        if obj is None:
            continue
        for same, fullname in _documented(env).get(id(obj), []):
            if same is obj and fullname.rpartition(".")[2] == last and fullname != target:
                return env.get_domain("py").resolve_xref(
                    env, node["refdoc"], app.builder, node["reftype"], fullname, node, contnode)
        if _undocumented(obj):
            return contnode  # a real object without a docstring has no entry to link to: its name, unlinked
        return None
    if node["reftype"] == "attr" and scopes and _set_in_init(scopes, target):
        return contnode  # an instance attribute (set in __init__) has no entry either
    return None


def _undocumented(obj) -> bool:
    """Whether autodoc has nothing to say about ``obj``: a constant, or a function or class without a docstring."""
    if isinstance(obj, (staticmethod, classmethod)):
        obj = obj.__func__
    if isinstance(obj, property):
        obj = obj.fget
    if inspect.isroutine(obj) or isinstance(obj, type):
        return not (vars(obj).get("__doc__") if isinstance(obj, type) else obj.__doc__)
    return not inspect.ismodule(obj)


def _set_in_init(scopes: list[str], target: str) -> bool:
    """Whether ``__init__`` of the innermost class among ``scopes`` (or of ``Class`` in ``Class.attr``) sets ``self.attr``."""
    owner, _, attr = target.rpartition(".")
    for scope in scopes:
        cls = _python_object(f"{scope}.{owner}" if owner else scope)
        if isinstance(cls, type):
            break
    else:
        return False
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        try:
            source = inspect.getsource(init) if init is not None else ""
        except (OSError, TypeError):
            continue
        if re.search(rf"\bself\.{re.escape(attr)}\b\s*(?::[^=]+)?=[^=]|\bself\.{re.escape(attr)}\s*,", source):
            return True
    return False


_PROSE_TYPE = re.compile(r"^:type: (?P<text>[^\[\]`]*\s[^\[\]`]*)$")


def _prose_not_type(app, what, name, obj, options, lines):
    """Undoes napoleon's reading of ``"Prose: more prose"`` as ``"type: description"``.

    For a property, an attribute or a constant, napoleon takes what stands
    before the first colon of the first line for its type. This library's
    one-liners are prose (``"The largest trusted error: P_c(E) or ..."``);
    a "type" with a space and no brackets is put back at the front.
    """
    if what not in ("attribute", "property", "data"):
        return
    for i, line in enumerate(lines):
        m = _PROSE_TYPE.match(line)
        if m:
            del lines[i]
            if i and not lines[i - 1].strip():
                del lines[i - 1]
            lines[0] = f"{m.group('text')}: {lines[0]}"
            return


def _command_help_text(app, what, name, obj, options, lines):
    """``torchrl_aui.cli``'s docstring is the command's ``--help`` text, laid out as plain text: show it verbatim."""
    if what == "module" and name == "torchrl_aui.cli":
        lines[:] = [".. code-block:: text", ""] + [f"   {line}" if line else "" for line in lines]


def _module_signature(app, what, name, obj, options, signature, return_annotation):
    """The ``__init__`` signature of a torch module class, instead of ``(*args, **kwargs)``.

    tensordict's ``TensorDictModuleBase`` defines ``__new__(cls, *args,
    **kwargs)``, which autodoc prefers to the class's own ``__init__``.
    """
    if what not in ("class", "exception") or signature != "(*args, **kwargs)" or "__init__" not in dir(obj):
        return None
    try:
        sig = sphinx_inspect.signature(obj.__init__, bound_method=True, type_aliases=app.config.autodoc_type_aliases)
    except (TypeError, ValueError):
        return None
    return sphinx_inspect.stringify_signature(sig, show_return_annotation=False), return_annotation


def _dataclass_factories(app, what, name, obj, options, signature, return_annotation):
    """Shows a dataclass field's ``default_factory`` as a call (``state: dict = dict()``).

    ``inspect`` writes such a default as ``<factory>``, which is no Python, so
    Sphinx could not parse the signature and would split it at every comma.
    """
    if what != "class" or not signature or "<factory>" not in signature or not dataclasses.is_dataclass(obj):
        return None
    for f in dataclasses.fields(obj):
        if f.default_factory is not dataclasses.MISSING:
            factory = getattr(f.default_factory, "__qualname__", "...")
            signature = re.sub(rf"(\b{f.name}\b.*?)=\s*<factory>", rf"\g<1>= {factory}()", signature, count=1)
    return signature, return_annotation


def setup(app):
    app.add_post_transform(FolderLinks)
    app.connect("source-read", _title_generated_table)
    app.connect("autodoc-process-docstring", _data_docstring, priority=400)
    app.connect("autodoc-process-docstring", _command_help_text, priority=400)
    app.connect("autodoc-process-docstring", _prose_not_type, priority=600)  # after napoleon (500)
    app.connect("autodoc-process-signature", _module_signature)
    app.connect("autodoc-process-signature", _dataclass_factories)
    app.connect("missing-reference", _resolve_like_python)
    return {"parallel_read_safe": True}
