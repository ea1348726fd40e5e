"""One module per command group; `fd.cli` registers their functions as commands."""
