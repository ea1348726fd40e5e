-- Ablation table: one row per method that has settings (`method_settings`) and metrics, with
-- the settings in which it differs from the base as one "Changes" column (key=value, by key;
-- `key=–` where the method lacks a key the base has): a report's columns are fixed, so the
-- changed settings are listed, not spread over columns. A method with fewer than half of the
-- base's setting keys is another model's configuration (a baseline, the forecaster), not a
-- variant of the base: its Changes are `model=` its `method` setting (else its producer
-- command) and `source=` the method it was made from. Then AP_f per subclass and mAP_f
-- (subclass 'mean') at K=1 and K=5 and the mAP_f difference to the base in points (Δ).
-- AP in percent, threshold-averaged (threshold_m IS NULL).
-- Base: $base, else the method the `methods` table records with role 'base'. "95 % CI Δ" is the
-- paired 95 % interval of Δ from `metric_differences` (`fd evaluate --bootstrap B`: every method
-- on the same cluster resamples; empty without), and "Δ ≠ 0 at 95 %" lists the K at which that
-- interval excludes 0. A second training seed of the base is one more row: its Δ and interval
-- are training noise plus evaluation noise (the interval covers only the latter).
-- Parameters: $class (e.g. 'car'), $base (a method name or NULL). The tables it reads are the
-- placeholders {metrics}, {differences}, {settings}, {methods} (the directives below);
-- ablation_seeds.sql reads the same query over the groups of training seeds.
-- @metrics: metrics
-- @differences: metric_differences
-- @settings: method_settings
-- @methods: methods
-- {sd_ap}, {sd1}, {sd5}: nothing here; ablation_seeds.sql's sd-over-seeds columns
-- @sd_ap:
-- @sd1:
-- @sd5:
-- @title: Ablation: AP_f against the base
-- @higher: K=1 static AP_f | K=1 linear AP_f | K=1 non-linear AP_f | K=1 mAP_f | K=5 static AP_f | K=5 linear AP_f | K=5 non-linear AP_f | K=5 mAP_f
-- @decimals 1: K=1 static AP_f | K=1 linear AP_f | K=1 non-linear AP_f | K=1 mAP_f | Δ K=1 mAP_f | K=5 static AP_f | K=5 linear AP_f | K=5 non-linear AP_f | K=5 mAP_f | Δ K=5 mAP_f
WITH roles AS (
    SELECT coalesce($base, (SELECT min(method) FROM {methods} WHERE role = 'base')) AS base
),
s AS (SELECT method, "key", value FROM {settings}),
base_s AS (SELECT "key", value FROM s WHERE method = (SELECT base FROM roles)),
keys AS (SELECT DISTINCT "key" FROM s),
-- methods that share at least half of the base's keys are compared key by key
variants AS (
    SELECT s.method
    FROM s JOIN base_s b USING ("key")
    GROUP BY s.method
    HAVING 2 * count(*) >= (SELECT count(*) FROM base_s)
),
other_models AS (
    SELECT
        m.method,
        concat_ws(', ', 'model=' || coalesce(ms.value,
                                             regexp_replace(t.producer, '^(experiment|fd) ', '')),
                  'source=' || t.source_method) AS changes
    FROM (SELECT DISTINCT method FROM s WHERE method NOT IN (SELECT method FROM variants)) m
    LEFT JOIN s ms ON ms.method = m.method AND ms."key" = 'method'
    LEFT JOIN {methods} t ON t.method = m.method
),
changed AS (
    SELECT
        m.method,
        string_agg(k."key" || '=' || CASE WHEN v."key" IS NULL THEN '–'
                                         ELSE coalesce(v.value, 'null') END,
                   ', ' ORDER BY k."key") AS changes
    FROM variants m
    CROSS JOIN keys k
    LEFT JOIN s v ON v.method = m.method AND v."key" = k."key"
    LEFT JOIN base_s b ON b."key" = k."key"
    WHERE (v."key" IS NOT NULL OR b."key" IS NOT NULL)
      AND NOT (v."key" IS NOT NULL AND b."key" IS NOT NULL AND v.value IS NOT DISTINCT FROM b.value)
    GROUP BY m.method
    UNION ALL
    SELECT method, changes FROM other_models
),
ap AS (
    SELECT
        method,
        max(value) FILTER (WHERE k = 1 AND subclass = 'static') AS f1s,
        max(value) FILTER (WHERE k = 1 AND subclass = 'linear') AS f1l,
        max(value) FILTER (WHERE k = 1 AND subclass = 'nonlinear') AS f1n,
        max(value) FILTER (WHERE k = 1 AND subclass = 'mean') AS f1m,
        max(value) FILTER (WHERE k = 5 AND subclass = 'static') AS f5s,
        max(value) FILTER (WHERE k = 5 AND subclass = 'linear') AS f5l,
        max(value) FILTER (WHERE k = 5 AND subclass = 'nonlinear') AS f5n,
        max(value) FILTER (WHERE k = 5 AND subclass = 'mean') AS f5m{sd_ap}
    FROM {metrics}
    WHERE "class" = $class AND threshold_m IS NULL AND metric = 'AP_f'
    GROUP BY method
),
diff AS (
    SELECT
        method,
        max(ci_low) FILTER (WHERE k = 1) AS lo1, max(ci_high) FILTER (WHERE k = 1) AS hi1,
        max(ci_low) FILTER (WHERE k = 5) AS lo5, max(ci_high) FILTER (WHERE k = 5) AS hi5
    FROM {differences}
    WHERE versus = (SELECT base FROM roles) AND "class" = $class AND metric = 'AP_f'
          AND subclass = 'mean'
    GROUP BY method
),
rows AS (
    SELECT ap.*, c.changes, diff.lo1, diff.hi1, diff.lo5, diff.hi5,
           ap.f1m - b.f1m AS d1, ap.f5m - b.f5m AS d5,
           ap.method = (SELECT base FROM roles) AS is_base
    FROM ap
    JOIN (SELECT DISTINCT method FROM s) sm USING (method)
    LEFT JOIN changed c USING (method)
    LEFT JOIN diff USING (method)
    JOIN ap b ON b.method = (SELECT base FROM roles)
)
SELECT
    method AS "Method",
    CASE WHEN is_base THEN '(base)' ELSE coalesce(changes, '(none)') END AS "Changes",
    round(100 * f1s, 1) AS "K=1 static AP_f", round(100 * f1l, 1) AS "K=1 linear AP_f",
    round(100 * f1n, 1) AS "K=1 non-linear AP_f", round(100 * f1m, 1) AS "K=1 mAP_f",{sd1}
    round(100 * d1, 1) AS "Δ K=1 mAP_f",
    CASE WHEN lo1 IS NOT NULL THEN printf('[%.1f, %.1f]', 100 * lo1, 100 * hi1) END
        AS "95 % CI Δ K=1",
    round(100 * f5s, 1) AS "K=5 static AP_f", round(100 * f5l, 1) AS "K=5 linear AP_f",
    round(100 * f5n, 1) AS "K=5 non-linear AP_f", round(100 * f5m, 1) AS "K=5 mAP_f",{sd5}
    round(100 * d5, 1) AS "Δ K=5 mAP_f",
    CASE WHEN lo5 IS NOT NULL THEN printf('[%.1f, %.1f]', 100 * lo5, 100 * hi5) END
        AS "95 % CI Δ K=5",
    CASE WHEN is_base THEN NULL
         ELSE nullif(concat_ws(', ', CASE WHEN lo1 > 0 OR hi1 < 0 THEN 'K=1' END,
                                     CASE WHEN lo5 > 0 OR hi5 < 0 THEN 'K=5' END), '')
    END AS "Δ ≠ 0 at 95 %"
FROM rows
ORDER BY NOT is_base, method
