-- Joint detection and forecasting results over training seeds (`fd report --table results
-- --seeds`, fd experiment's seeds): the layout of paper Table 2, one row per group (a
-- configuration trained with several seeds: its methods <group>@s<seed>), each cell
-- "mean ± sd [ci_low, ci_high]" in percent: the mean and standard deviation over the group's
-- seeds and the two-level bootstrap interval (seeds, then the evaluation's cluster resamples;
-- `seed_metrics`, docs/metric.md "Seeds"). A group of one seed shows its value and its cluster
-- interval; a part missing is left out. The pivot is results.sql's.
-- Parameters: $class (e.g. 'car').
-- @title: Detection and forecasting AP over training seeds: mean ± sd [95 % two-level bootstrap interval] (paper Table 2)
-- @pivot: results
-- @metrics: seed_metrics
CASE WHEN value IS NULL THEN NULL
     ELSE printf('%.1f', 100 * value)
          || CASE WHEN sd IS NULL THEN '' ELSE printf(' ± %.1f', 100 * sd) END
          || CASE WHEN ci_low IS NULL THEN ''
                  ELSE printf(' [%.1f, %.1f]', 100 * ci_low, 100 * ci_high) END
END
