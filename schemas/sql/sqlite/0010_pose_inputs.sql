-- MachinePose v3 (issue 20): the inputs the pose filter used (uwb, floor, roadway,
-- inclinometer, odometry, standstill_plc, standstill_detected) as a JSON list; NULL for
-- poses of older versions.
ALTER TABLE machine_pose ADD COLUMN inputs_json TEXT;
