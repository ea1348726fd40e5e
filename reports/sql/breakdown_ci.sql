-- Metric breakdown with 95 % intervals (`fd report --table breakdown --ci`): the layout of paper
-- Table 1, one row per method for one class and one K, each cell "value [ci_low, ci_high]" from
-- an evaluation with `fd evaluate --bootstrap B` (a value alone where the row has no interval:
-- e.g. ADE@60 when some resample never reaches 60 % recall). ADE/FDE in metres (averaged over
-- the matching thresholds: threshold_m IS NULL); AP in percent. "ADE avg"/"FDE avg" are the
-- metrics ADE/FDE (averaged over recall, SPF2 style); mAP_f is the subclass 'mean' row.
-- The pivot is breakdown.sql's; this file's body is the cell expression over one metrics row.
-- Parameters: $class (e.g. 'car'), $k (1 or 5).
-- @title: Metric breakdown with 95 % cluster-bootstrap intervals (paper Table 1)
-- @pivot: breakdown
CASE WHEN value IS NULL THEN NULL
     WHEN metric LIKE 'AP%' AND ci_low IS NULL THEN printf('%.1f', 100 * value)
     WHEN metric LIKE 'AP%'
         THEN printf('%.1f [%.1f, %.1f]', 100 * value, 100 * ci_low, 100 * ci_high)
     WHEN ci_low IS NULL THEN printf('%.2f', value)
     ELSE printf('%.2f [%.2f, %.2f]', value, ci_low, ci_high)
END
