-- Joint detection and forecasting results with 95 % intervals (`fd report --table results --ci`):
-- the layout of paper Table 2 (per subclass AP_det and AP_f, then mAP_det and mAP_f, K=1 and
-- K=5; one row per method), each cell "value [ci_low, ci_high]" in percent from an evaluation
-- with `fd evaluate --bootstrap B` (a value alone where the row has no interval).
-- The pivot is results.sql's; this file's body is the cell expression over one metrics row.
-- Parameters: $class (e.g. 'car').
-- @title: Detection and forecasting AP with 95 % cluster-bootstrap intervals (paper Table 2)
-- @pivot: results
CASE WHEN value IS NULL THEN NULL
     WHEN ci_low IS NULL THEN printf('%.1f', 100 * value)
     ELSE printf('%.1f [%.1f, %.1f]', 100 * value, 100 * ci_low, 100 * ci_high)
END
