"""The dataset folder (collect → fit): its writer, reader, motion records and the training set."""
