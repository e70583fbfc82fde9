"""Mining the training demonstrations into the statistics file that ReGuide reads.

The proxy imports only `stats.schema` (the file's schema and loader) and `stats.embedding`
(how scene images are embedded for retrieval, which must match at mining and run time).
"""
