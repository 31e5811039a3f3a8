-- Runs are lever-arm calibrations or noise recordings (service-contract.md "Planning for
-- the IMU at hand"); every earlier run is a lever-arm run.
ALTER TABLE runs ADD COLUMN kind TEXT NOT NULL DEFAULT 'lever_arm'
    CHECK (kind IN ('lever_arm', 'noise'));
