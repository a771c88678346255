"""kf-service's clients: tracker simulator, recorder and report.

They speak only the public contract (``kf_service.wire`` and ``docs/protocol.md``).
"""
