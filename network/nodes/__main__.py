"""``python -m network.nodes NODE ...``: how the launcher starts each node process."""

from network.nodes import build_node_parser, exit_node_process, node_main

if __name__ == "__main__":
    exit_node_process(node_main(build_node_parser().parse_args()))
