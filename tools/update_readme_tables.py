"""Rewrite the README's parameter tables from the nodes' parameter tables (the code is the
source; test_parameters.py fails while they differ).

Run: .venv/bin/python tools/update_readme_tables.py"""

from pathlib import Path

from kecbf_ros.ros import controller_node, filter_node
from kecbf_ros.ros.parameters import markdown_table
from sim_bridge import sim_node

README = Path(__file__).resolve().parents[1] / "README.md"
HEADER = "| name | type | default | meaning [unit]; rule | live |"
# each table follows the first line that starts with its anchor
TABLES = [("Parameters (declared with descriptors", filter_node.PARAMETERS),
          ("Parameters (`config/sim.yaml`", sim_node.PARAMETERS),
          ("Parameters (`config/controller.yaml`", controller_node.PARAMETERS)]


def main() -> None:
    text = README.read_text()
    for anchor, table in TABLES:
        start = text.index(HEADER, text.index(anchor))
        end = text.index("\n\n", start)
        text = text[:start] + markdown_table(table) + text[end:]
    README.write_text(text)
    print(f"updated {len(TABLES)} tables in {README}")


if __name__ == "__main__":
    main()
