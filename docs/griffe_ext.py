"""A griffe extension for the API page: the docs inspect the live package (its docstrings
are completed at import), and inspection gives a module constant the docstring of its
*type* (``dict()``'s, ``list``'s, ``int``'s). Those are dropped; a constant's meaning is
in the docstring of the module or class that holds it."""

from __future__ import annotations

from typing import Any

import griffe


class DropBuiltinDocstrings(griffe.Extension):
    def on_attribute_instance(self, *, node: Any, attr: griffe.Attribute, agent: Any, **kwargs: Any) -> None:
        obj = getattr(node, "obj", None)
        doc = attr.docstring.value if attr.docstring else None
        type_doc = getattr(type(obj), "__doc__", None)
        if doc is not None and type(obj).__module__ == "builtins" and isinstance(type_doc, str):
            if doc.strip() == type_doc.strip():
                attr.docstring = None
