"""Render the generated parts of docs/nodes.md (parameter tables, status and ground-truth
fields) from the code's own tables: ``.venv/bin/python tools/update_docs.py``."""

from kecbf_ros.docs import NODES_DOC, updated

if __name__ == "__main__":
    text = NODES_DOC.read_text()
    new = updated(text)
    NODES_DOC.write_text(new)
    print(f"{NODES_DOC}: {'updated' if new != text else 'already up to date'}")
