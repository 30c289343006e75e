-- The roadway model of the site file (issue 20): [site.roadway] width, height and length on
-- site_info (NULL: the site describes no roadway), and its floor centreline point by point.
-- site_info's axis_* columns then come from the roadway (first to last point). Points no
-- longer in the site file stay with in_site_file = 0 (the writer has no DELETE).
ALTER TABLE site_info ADD COLUMN roadway_width_m DOUBLE NULL;
ALTER TABLE site_info ADD COLUMN roadway_height_m DOUBLE NULL;
ALTER TABLE site_info ADD COLUMN roadway_length_m DOUBLE NULL;

CREATE TABLE IF NOT EXISTS site_axis_point (
  site              VARCHAR(64)   NOT NULL,
  k                 INT           NOT NULL,
  x_m               DOUBLE        NOT NULL,
  y_m               DOUBLE        NOT NULL,
  z_m               DOUBLE        NOT NULL,
  chainage_m        DOUBLE        NOT NULL,
  in_site_file      INT           NOT NULL,
  written_t_ns      BIGINT        NOT NULL,
  PRIMARY KEY (site, k)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;
