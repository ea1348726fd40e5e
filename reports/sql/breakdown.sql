-- Metric breakdown, the layout of paper Table 1: one row per method, for one class and one K.
-- ADE/FDE in metres (averaged over the matching thresholds: threshold_m IS NULL); AP in percent.
-- "ADE avg"/"FDE avg" are the metrics ADE/FDE (averaged over recall, SPF2 style).
-- mAP_f is the evaluator's subclass 'mean' row (mean of static, linear, non-linear AP_f).
-- Parameters: $class (e.g. 'car'), $k (1 or 5). `{cell}` is each cell's expression over one
-- metrics row, the cell directive below; breakdown_ci.sql pivots its own cells with this file.
-- @cell: CASE WHEN metric LIKE 'AP%' THEN round(100 * value, 1) ELSE round(value, 2) END
-- @title: Metric breakdown (paper Table 1)
-- @lower: ADE@60 | FDE@60 | ADE@90 | FDE@90 | ADE avg | FDE avg
-- @higher: AP_f static | AP_f linear | AP_f non-linear | mAP_f
-- @decimals 2: ADE@60 | FDE@60 | ADE@90 | FDE@90 | ADE avg | FDE avg
-- @decimals 1: AP_f static | AP_f linear | AP_f non-linear | mAP_f
WITH m AS (
    SELECT method, subclass, metric, {cell} AS cell
    FROM metrics
    WHERE "class" = $class AND k = $k AND threshold_m IS NULL
)
SELECT
    method AS "Method",
    max(cell) FILTER (WHERE metric = 'ADE@60' AND subclass = 'all') AS "ADE@60",
    max(cell) FILTER (WHERE metric = 'FDE@60' AND subclass = 'all') AS "FDE@60",
    max(cell) FILTER (WHERE metric = 'ADE@90' AND subclass = 'all') AS "ADE@90",
    max(cell) FILTER (WHERE metric = 'FDE@90' AND subclass = 'all') AS "FDE@90",
    max(cell) FILTER (WHERE metric = 'ADE' AND subclass = 'all') AS "ADE avg",
    max(cell) FILTER (WHERE metric = 'FDE' AND subclass = 'all') AS "FDE avg",
    max(cell) FILTER (WHERE metric = 'AP_f' AND subclass = 'static') AS "AP_f static",
    max(cell) FILTER (WHERE metric = 'AP_f' AND subclass = 'linear') AS "AP_f linear",
    max(cell) FILTER (WHERE metric = 'AP_f' AND subclass = 'nonlinear') AS "AP_f non-linear",
    max(cell) FILTER (WHERE metric = 'AP_f' AND subclass = 'mean') AS "mAP_f"
FROM m
GROUP BY method
ORDER BY method
