"""Render the generated files from the code's own tables: the generated parts of
docs/nodes.md (parameter tables, status and ground-truth fields) and the Foxglove layout
config/foxglove_layout.json: ``.venv/bin/python tools/update_docs.py``."""

from kecbf_ros.docs import NODES_DOC, updated
from kecbf_ros.viz.layout import layout_json, layout_path

if __name__ == "__main__":
    for path, render in ((NODES_DOC, lambda text: updated(text)),
                         (layout_path(), lambda _: layout_json())):
        text = path.read_text() if path.exists() else ""
        new = render(text)
        path.write_text(new)
        print(f"{path}: {'updated' if new != text else 'already up to date'}")
