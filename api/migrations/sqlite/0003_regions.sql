-- Traffic operators may be limited to regions; flights know the regions their volumes touch.
ALTER TABLE operators ADD COLUMN regions TEXT NOT NULL DEFAULT '';
ALTER TABLE flights ADD COLUMN regions TEXT NOT NULL DEFAULT '';
