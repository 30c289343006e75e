-- MachinePose v2 (issue 14): the pose's 1-sigma, propagated from the tags' covariances through
-- the rigid fit; NULL where it is not known (v1 poses, a singular fit).
ALTER TABLE machine_pose ADD COLUMN sigma_x_m DOUBLE NULL;
ALTER TABLE machine_pose ADD COLUMN sigma_y_m DOUBLE NULL;
ALTER TABLE machine_pose ADD COLUMN sigma_z_m DOUBLE NULL;
ALTER TABLE machine_pose ADD COLUMN sigma_heading_deg DOUBLE NULL;
ALTER TABLE machine_pose ADD COLUMN sigma_pitch_deg DOUBLE NULL;
ALTER TABLE machine_pose ADD COLUMN sigma_roll_deg DOUBLE NULL;
