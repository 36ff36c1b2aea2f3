"""The labels stage: one episode's 20 Hz timeline -> training samples (:mod:`.stage`), with the GPS
fit of its goals (:mod:`.geo`)."""
