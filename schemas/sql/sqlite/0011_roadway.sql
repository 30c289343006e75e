-- The roadway model of the site file (issue 20): [site.roadway] width, height and length on
-- site_info (NULL: the site describes no roadway), and its floor centreline point by point.
-- site_info's axis_* columns then come from the roadway (first to last point). Points no
-- longer in the site file stay with in_site_file = 0 (the writer has no DELETE).
ALTER TABLE site_info ADD COLUMN roadway_width_m REAL;
ALTER TABLE site_info ADD COLUMN roadway_height_m REAL;
ALTER TABLE site_info ADD COLUMN roadway_length_m REAL;

CREATE TABLE IF NOT EXISTS site_axis_point (
  site         TEXT    NOT NULL,
  k            INTEGER NOT NULL,
  x_m          REAL    NOT NULL,
  y_m          REAL    NOT NULL,
  z_m          REAL    NOT NULL,
  chainage_m   REAL    NOT NULL,
  in_site_file INTEGER NOT NULL,
  written_t_ns INTEGER NOT NULL,
  PRIMARY KEY (site, k)
) STRICT;
