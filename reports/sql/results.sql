-- Joint detection and forecasting results, the layout of paper Table 2: per subclass AP_det and
-- AP_f, then mAP_det and mAP_f (subclass 'mean'), for K=1 and K=5; one row per method.
-- AP in percent, threshold-averaged (threshold_m IS NULL). AP_det rows are read at the same K;
-- where the evaluator wrote AP_det only for K=1 (it does not depend on K there), that is used.
-- Parameters: $class (e.g. 'car'). `{cell}` is each cell's expression over one metrics row, the
-- cell directive below, and {metrics} the table it reads; results_ci.sql and results_seeds.sql
-- pivot their own cells (and table) with this file (reports/render.py).
-- @cell: round(100 * value, 1)
-- @metrics: metrics
-- @title: Detection and forecasting AP (paper Table 2)
-- @higher: K=1 static AP_det | K=1 static AP_f | K=1 linear AP_det | K=1 linear AP_f | K=1 non-linear AP_det | K=1 non-linear AP_f | K=1 mAP_det | K=1 mAP_f | K=5 static AP_det | K=5 static AP_f | K=5 linear AP_det | K=5 linear AP_f | K=5 non-linear AP_det | K=5 non-linear AP_f | K=5 mAP_det | K=5 mAP_f
-- @decimals 1: K=1 static AP_det | K=1 static AP_f | K=1 linear AP_det | K=1 linear AP_f | K=1 non-linear AP_det | K=1 non-linear AP_f | K=1 mAP_det | K=1 mAP_f | K=5 static AP_det | K=5 static AP_f | K=5 linear AP_det | K=5 linear AP_f | K=5 non-linear AP_det | K=5 non-linear AP_f | K=5 mAP_det | K=5 mAP_f
WITH m AS (
    SELECT method, subclass, metric, k, {cell} AS cell
    FROM {metrics}
    WHERE "class" = $class AND threshold_m IS NULL AND metric IN ('AP_det', 'AP_f')
),
v AS (
    SELECT
        method,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'static') AS d1s,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'static') AS f1s,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'linear') AS d1l,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'linear') AS f1l,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'nonlinear') AS d1n,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'nonlinear') AS f1n,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'mean') AS d1m,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'mean') AS f1m,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'static') AS d5s,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'static') AS f5s,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'linear') AS d5l,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'linear') AS f5l,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'nonlinear') AS d5n,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'nonlinear') AS f5n,
        max(cell) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'mean') AS d5m,
        max(cell) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'mean') AS f5m
    FROM m
    GROUP BY method
)
SELECT
    method AS "Method",
    d1s AS "K=1 static AP_det", f1s AS "K=1 static AP_f",
    d1l AS "K=1 linear AP_det", f1l AS "K=1 linear AP_f",
    d1n AS "K=1 non-linear AP_det", f1n AS "K=1 non-linear AP_f",
    d1m AS "K=1 mAP_det", f1m AS "K=1 mAP_f",
    coalesce(d5s, d1s) AS "K=5 static AP_det",
    f5s AS "K=5 static AP_f",
    coalesce(d5l, d1l) AS "K=5 linear AP_det",
    f5l AS "K=5 linear AP_f",
    coalesce(d5n, d1n) AS "K=5 non-linear AP_det",
    f5n AS "K=5 non-linear AP_f",
    coalesce(d5m, d1m) AS "K=5 mAP_det",
    f5m AS "K=5 mAP_f"
FROM v
ORDER BY method
