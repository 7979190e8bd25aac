"""The service fixtures (a real ``brass serve`` on 127.0.0.1 with a real worker and a
SQLite file in tmp_path), shared with tests/service."""

from tests.service.conftest import heavy_doc, server, start_server  # noqa: F401
