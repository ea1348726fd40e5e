-- Joint detection and forecasting results, the layout of paper Table 2: per subclass AP_det and
-- AP_f, then mAP_det and mAP_f (subclass 'mean'), for K=1 and K=5; one row per method.
-- AP in percent, threshold-averaged (threshold_m IS NULL). AP_det rows are read at the same K;
-- where the evaluator wrote AP_det only for K=1 (it does not depend on K there), that is used.
-- Parameters: $class (e.g. 'car').
-- @title: Detection and forecasting AP (paper Table 2)
-- @higher: K=1 static AP_det | K=1 static AP_f | K=1 linear AP_det | K=1 linear AP_f | K=1 non-linear AP_det | K=1 non-linear AP_f | K=1 mAP_det | K=1 mAP_f | K=5 static AP_det | K=5 static AP_f | K=5 linear AP_det | K=5 linear AP_f | K=5 non-linear AP_det | K=5 non-linear AP_f | K=5 mAP_det | K=5 mAP_f
-- @decimals 1: K=1 static AP_det | K=1 static AP_f | K=1 linear AP_det | K=1 linear AP_f | K=1 non-linear AP_det | K=1 non-linear AP_f | K=1 mAP_det | K=1 mAP_f | K=5 static AP_det | K=5 static AP_f | K=5 linear AP_det | K=5 linear AP_f | K=5 non-linear AP_det | K=5 non-linear AP_f | K=5 mAP_det | K=5 mAP_f
WITH m AS (
    SELECT method, subclass, metric, k, value
    FROM metrics
    WHERE "class" = $class AND threshold_m IS NULL AND metric IN ('AP_det', 'AP_f')
),
v AS (
    SELECT
        method,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'static') AS d1s,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'static') AS f1s,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'linear') AS d1l,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'linear') AS f1l,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'nonlinear') AS d1n,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'nonlinear') AS f1n,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 1 AND subclass = 'mean') AS d1m,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 1 AND subclass = 'mean') AS f1m,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'static') AS d5s,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'static') AS f5s,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'linear') AS d5l,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'linear') AS f5l,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'nonlinear') AS d5n,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'nonlinear') AS f5n,
        max(value) FILTER (WHERE metric = 'AP_det' AND k = 5 AND subclass = 'mean') AS d5m,
        max(value) FILTER (WHERE metric = 'AP_f' AND k = 5 AND subclass = 'mean') AS f5m
    FROM m
    GROUP BY method
)
SELECT
    method AS "Method",
    round(100 * d1s, 1) AS "K=1 static AP_det", round(100 * f1s, 1) AS "K=1 static AP_f",
    round(100 * d1l, 1) AS "K=1 linear AP_det", round(100 * f1l, 1) AS "K=1 linear AP_f",
    round(100 * d1n, 1) AS "K=1 non-linear AP_det", round(100 * f1n, 1) AS "K=1 non-linear AP_f",
    round(100 * d1m, 1) AS "K=1 mAP_det", round(100 * f1m, 1) AS "K=1 mAP_f",
    round(100 * coalesce(d5s, d1s), 1) AS "K=5 static AP_det",
    round(100 * f5s, 1) AS "K=5 static AP_f",
    round(100 * coalesce(d5l, d1l), 1) AS "K=5 linear AP_det",
    round(100 * f5l, 1) AS "K=5 linear AP_f",
    round(100 * coalesce(d5n, d1n), 1) AS "K=5 non-linear AP_det",
    round(100 * f5n, 1) AS "K=5 non-linear AP_f",
    round(100 * coalesce(d5m, d1m), 1) AS "K=5 mAP_det",
    round(100 * f5m, 1) AS "K=5 mAP_f"
FROM v
ORDER BY method
