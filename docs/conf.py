"""Sphinx configuration of the taskmp_drake documentation.

Build: ``pip install -e '.[docs]' && python -m sphinx -W --keep-going -b html docs docs/_build/html``
(warnings are errors, as in CI). The gallery runs every ``examples/plot_*.py`` script.
"""

import taskmp_drake

project = "taskmp_drake"
author = "the taskmp_drake developers"
copyright = "2026, the taskmp_drake developers (BSD-3-Clause)"
version = release = taskmp_drake.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.viewcode",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]

exclude_patterns = ["_build", "design.md"]
templates_path = []
html_static_path = ["_static"]
html_theme = "furo"
html_title = f"taskmp_drake {release}"

# API pages: members in source order, no inherited members (the scikit-learn base classes'
# methods are documented there)
autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "description"
autosummary_generate = False
numpydoc_show_class_members = False  # autodoc lists them; a second table would repeat them
numpydoc_xref_param_type = False

sphinx_gallery_conf = {
    "examples_dirs": "../examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "abort_on_example_error": True,  # a failing example fails the build
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "image_scrapers": ("matplotlib",),
    "show_memory": False,
}


# ---------------------------------------------------------------------------------------------
# The docstrings are written as plain text with ASCII mathematics (|q_v|^2, fitted attributes
# such as n_iter_ in prose); in reStructuredText "|x|" is a substitution and "name_" a link. This
# hook (after numpydoc) escapes both outside literals, roles and directives, so the pages show
# what the source says.
import re  # noqa: E402

_PROTECTED = re.compile(r"(``.+?``|:[\w:]+:`[^`]*`|`[^`]*`_?)")
_TRAILING_UNDERSCORE = re.compile(r"(?<=\w)_(?![\w`])")


def _escape_text(text):
    text = text.replace("|", r"\|")
    return _TRAILING_UNDERSCORE.sub(r"\\_", text)


def _escape_line(line):
    parts = _PROTECTED.split(line)
    out = []
    for k, part in enumerate(parts):
        if k % 2:  # a protected span; a literal directly followed by a letter needs "\ "
            nxt = parts[k + 1] if k + 1 < len(parts) else ""
            out.append(part + ("\\ " if part.endswith("``") and nxt[:1].isalnum() else ""))
        else:
            out.append(_escape_text(part))
    return "".join(out)


def _escape_docstring(app, what, name, obj, options, lines):
    literal_indent = None
    open_literal = False  # an inline literal ``...`` continued from the line before
    for i, line in enumerate(lines):
        stripped = line.lstrip()
        indent = len(line) - len(stripped)
        if literal_indent is not None:
            if not stripped or indent > literal_indent:
                continue
            literal_indent = None
        if stripped.startswith(".. ") or stripped.startswith(":"):
            if stripped.rstrip().endswith("::"):
                literal_indent = indent
            continue
        head, rest = "", line
        if open_literal:
            end = line.find("``")
            if end < 0:
                continue
            head, rest = line[:end + 2], line[end + 2:]
        open_literal = rest.count("``") % 2 == 1
        if open_literal:
            start = rest.rfind("``")
            lines[i] = head + _escape_line(rest[:start]) + rest[start:]
        else:
            lines[i] = head + _escape_line(rest)
        if stripped.rstrip().endswith("::"):
            literal_indent = indent


def _skip_member(app, what, name, obj, skip, options):
    # scikit-learn's generated metadata-routing setters (set_fit_request, ...) are its own API
    if name.startswith("set_") and name.endswith("_request"):
        return True
    return None


def setup(app):
    app.connect("autodoc-process-docstring", _escape_docstring, priority=900)
    app.connect("autodoc-skip-member", _skip_member)
