"""What a task's model is: a model by name, a model document's file, or the document inline.

A task's ``model`` (``schemas/task.schema.json``) holds exactly one of

* ``name``: a built-in model, a mechanism document shipped in the package, a model class
  of an installed package (entry-point group ``flexinv.models``) or a document the service
  serves (``flexinv serve --models DIR``);
* ``file``: the path of a model document (``schemas/model.schema.json``), relative to the
  task file. The front ends that read files (``flexinv solve``, ``flexinv batch``, the
  Python API) replace it by the document inline (:func:`inline_model_file`) before the
  task is solved or sent, so that the task, and the result document that carries it, is
  self-contained. The service never reads a file a network task names
  (:func:`refuse_model_file`);
* ``document``: the model document inline.

No CasADi here: the service's transports and the clients use this module.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError

__all__ = ["INLINE_KEY", "MAX_DOCUMENT_BYTES", "document_digest", "inline_model_file",
           "load_model_documents", "model_name", "read_model_document", "refuse_model_file",
           "transport_key"]

#: the key segment of the Zenoh queryable for tasks that carry their model inline
#: (``<prefix>/inversion/_document``): not a model name (those start with a letter)
INLINE_KEY = "_document"

#: largest model document [bytes of compact JSON]; beyond it ``invalid_task``
MAX_DOCUMENT_BYTES = 65536


def model_name(spec: Mapping[str, Any]) -> str | None:
    """The name of a task's ``model``: its ``name``, or its inline document's; None for a
    ``file`` not yet read."""
    if "document" in spec and isinstance(spec["document"], Mapping):
        return spec["document"].get("name")
    return spec.get("name")


def transport_key(task: Mapping[str, Any]) -> str:
    """The model segment of the Zenoh key a task is sent to: the model's name, or
    :data:`INLINE_KEY` for a model document inline.

    Raises
    ------
    FlexinvError
        ``invalid_task`` for a ``model.file`` (read it first: :func:`inline_model_file`).
    """
    spec = task.get("model") if isinstance(task, Mapping) else None
    if not isinstance(spec, Mapping):
        raise FlexinvError("invalid_task", "task field /model/name: is required but missing",
                           "/model/name")
    if "document" in spec:
        return INLINE_KEY
    if "file" in spec:
        refuse_model_file(task)
    name = spec.get("name")
    if not isinstance(name, str) or not name or any(c in name for c in "/*$?#"):
        raise FlexinvError("invalid_task", f"task field /model/name: {name!r} is not a model "
                                           "name", "/model/name")
    return name


def refuse_model_file(task: Mapping[str, Any]) -> None:
    """Refuse a task whose model is a file (``invalid_task`` at ``/model/file``): a task
    that came over the network never makes the service read a file."""
    spec = task.get("model") if isinstance(task, Mapping) else None
    if isinstance(spec, Mapping) and "file" in spec:
        raise FlexinvError(
            "invalid_task", f"task field /model/file: {str(spec['file'])[:200]!r}: the "
            "service does not read files named by a task; send the model document inline "
            "(\"model\": {\"document\": {...}}) or the name of a model it serves",
            "/model/file")


def document_digest(doc: Mapping[str, Any]) -> str:
    """The canonical hash of a model document: the hex SHA-256 of its canonical JSON (key
    order, whitespace and ``1`` against ``1.0`` do not change it)."""
    from flexinv.schemas.ids import hash_form

    return hashlib.sha256(json_io.canonical_json(hash_form(dict(doc), "/model/document"))
                          ).hexdigest()


def read_model_document(path: str | Path, where: str = "/model/file") -> dict[str, Any]:
    """Read and validate a model document (``schemas/model.schema.json``).

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``where`` if the file cannot be read, is larger than
        :data:`MAX_DOCUMENT_BYTES` or is not a valid model document.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FlexinvError("invalid_task", f"{where}: cannot read the model document "
                                           f"{str(path)!r}: {exc.strerror}", where) from exc
    if len(data) > 4 * MAX_DOCUMENT_BYTES:  # indented JSON is larger than its compact form
        raise FlexinvError("invalid_task", f"{where}: {str(path)!r} has {len(data)} bytes, "
                           f"a model document at most {MAX_DOCUMENT_BYTES} (compact)", where)
    doc = json_io.loads(data)
    try:
        validation.validate(doc, "model")
    except FlexinvError as exc:
        raise FlexinvError(exc.code, f"{path.name}: {exc}", exc.path, exc.details) from exc
    return doc


def inline_model_file(task: dict[str, Any], base: str | Path | None) -> dict[str, Any]:
    """The task with its ``model.file`` replaced by the document it names (read relative to
    ``base``, the task file's folder; None: the working directory). A task without a file
    is returned as it is.

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/model/file`` as :func:`read_model_document`.
    """
    spec = task.get("model") if isinstance(task, Mapping) else None
    if not isinstance(spec, Mapping) or "file" not in spec:
        return task
    name = spec["file"]
    if not isinstance(name, str) or not name:
        raise FlexinvError("invalid_task", f"task field /model/file: {name!r} is not a path",
                           "/model/file")
    path = Path(name).expanduser()
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    out = dict(task)
    out["model"] = {k: v for k, v in spec.items() if k != "file"}
    out["model"]["document"] = read_model_document(path)
    return out


def load_model_documents(folder: str | Path, reserved: set[str] | frozenset[str] = frozenset()
                         ) -> dict[str, dict[str, Any]]:
    """Every model document ``*.json`` of ``folder``, by its ``name``.

    Parameters
    ----------
    folder : str or Path
    reserved : set of str
        Names already taken (the built-in models): a document of such a name is refused.

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming the file: unreadable, invalid, a name used twice or taken.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FlexinvError("invalid_task", f"--models {str(folder)!r} is not a directory")
    docs: dict[str, dict[str, Any]] = {}
    files: dict[str, Path] = {}
    for path in sorted(folder.glob("*.json")):
        doc = read_model_document(path, "")
        name = doc["name"]
        if name in reserved:
            raise FlexinvError("invalid_task", f"{path}: model name {name!r} is taken by a "
                                               "built-in model; rename the document", "/name")
        if name in docs:
            raise FlexinvError("invalid_task", f"{path}: model name {name!r} is used by "
                                               f"{files[name].name} too", "/name")
        docs[name], files[name] = doc, path
    return docs
