"""Reports over fd tables: DuckDB SQL files (reports/sql), rendering, `fd query`, plots."""
