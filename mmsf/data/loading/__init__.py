"""From shards to training batches: ``LoaderConfig`` (``config``), the batch types (``batch``), sample
decoding (``decode``), shared-memory batch buffers (``buffers``), the paper's augmentations
(``augment``) and the WebDataset loader itself (``loader``)."""
