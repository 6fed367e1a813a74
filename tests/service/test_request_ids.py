"""X-Request-ID on every answer, in error bodies and in log lines, over the real app."""

from __future__ import annotations

import logging
import re

from service_testkit import form, frame_files, make_client

from service.request_ids import HEADER, RequestIdFilter, valid_request_id

GENERATED = re.compile(r"[0-9a-f]{32}")


def test_every_answer_has_a_request_id_and_a_clients_own_is_kept(client):
    ok = client.post("/plan", files=frame_files(), data=form(k=1))
    assert ok.status_code == 200 and GENERATED.fullmatch(ok.headers[HEADER])
    other = client.post("/plan", files=frame_files(), data=form(k=1))
    assert other.headers[HEADER] != ok.headers[HEADER]
    mine = client.get("/healthz", headers={HEADER: "edge-7f3a:42"})
    assert mine.headers[HEADER] == "edge-7f3a:42"


def test_an_unsafe_client_id_is_replaced():
    for bad in ("has space", "x" * 129, "semi;colon", ""):
        assert not valid_request_id(bad)
    assert valid_request_id("0f8fad5b-d9cb-469f-a165-70867728950e")


def test_error_bodies_carry_the_request_id(client):
    refused = client.post("/plan", files=frame_files(), data=form(k=99), headers={HEADER: "bad k"})
    assert refused.status_code == 422
    request_id = refused.headers[HEADER]
    assert GENERATED.fullmatch(request_id)  # "bad k" has a space: replaced
    assert refused.json()["error"]["request_id"] == request_id
    missing = client.get("/no-such-route", headers={HEADER: "trace-1"})
    assert missing.status_code == 404 and missing.json()["error"]["request_id"] == "trace-1"


def test_refusals_of_the_api_key_middleware_carry_the_request_id(model):
    with make_client(model, api_keys="key-0123456789", warmup=False) as guarded:
        refused = guarded.post("/plan", files=frame_files(), data=form(), headers={HEADER: "r-401"})
        assert refused.status_code == 401 and refused.headers[HEADER] == "r-401"
        assert refused.json()["error"]["request_id"] == "r-401"


def test_log_records_get_the_request_id_or_a_dash():
    record = logging.LogRecord("x", logging.INFO, __file__, 1, "message", None, None)
    assert RequestIdFilter().filter(record) and record.request_id == "-"
