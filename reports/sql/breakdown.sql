-- Metric breakdown, the layout of paper Table 1: one row per method, for one class and one K.
-- ADE/FDE in metres (averaged over the matching thresholds: threshold_m IS NULL); AP in percent.
-- "ADE avg"/"FDE avg" are the metrics ADE/FDE (averaged over recall, SPF2 style).
-- mAP_f is the evaluator's subclass 'mean' row (mean of static, linear, non-linear AP_f).
-- Parameters: $class (e.g. 'car'), $k (1 or 5).
-- @title: Metric breakdown (paper Table 1)
-- @lower: ADE@60 | FDE@60 | ADE@90 | FDE@90 | ADE avg | FDE avg
-- @higher: AP_f static | AP_f linear | AP_f non-linear | mAP_f
-- @decimals 2: ADE@60 | FDE@60 | ADE@90 | FDE@90 | ADE avg | FDE avg
-- @decimals 1: AP_f static | AP_f linear | AP_f non-linear | mAP_f
WITH m AS (
    SELECT method, subclass, metric, value
    FROM metrics
    WHERE "class" = $class AND k = $k AND threshold_m IS NULL
)
SELECT
    method AS "Method",
    round(max(value) FILTER (WHERE metric = 'ADE@60' AND subclass = 'all'), 2) AS "ADE@60",
    round(max(value) FILTER (WHERE metric = 'FDE@60' AND subclass = 'all'), 2) AS "FDE@60",
    round(max(value) FILTER (WHERE metric = 'ADE@90' AND subclass = 'all'), 2) AS "ADE@90",
    round(max(value) FILTER (WHERE metric = 'FDE@90' AND subclass = 'all'), 2) AS "FDE@90",
    round(max(value) FILTER (WHERE metric = 'ADE' AND subclass = 'all'), 2) AS "ADE avg",
    round(max(value) FILTER (WHERE metric = 'FDE' AND subclass = 'all'), 2) AS "FDE avg",
    round(100 * max(value) FILTER (WHERE metric = 'AP_f' AND subclass = 'static'), 1)
        AS "AP_f static",
    round(100 * max(value) FILTER (WHERE metric = 'AP_f' AND subclass = 'linear'), 1)
        AS "AP_f linear",
    round(100 * max(value) FILTER (WHERE metric = 'AP_f' AND subclass = 'nonlinear'), 1)
        AS "AP_f non-linear",
    round(100 * max(value) FILTER (WHERE metric = 'AP_f' AND subclass = 'mean'), 1) AS "mAP_f"
FROM m
GROUP BY method
ORDER BY method
