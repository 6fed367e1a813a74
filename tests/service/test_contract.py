"""The contract fixes a schemathesis run found, one test each (test_openapi_fuzz.py runs it whole):
schema-valid requests accepted, Allow correct on every path, header errors before admission, the
schema stating what validation enforces."""

from __future__ import annotations

import base64
import json

import pytest
from fastapi.testclient import TestClient
from service_testkit import EGO, form, frame_files, image_bytes, make_client, settings_for_tests

from service.app import create_app

TRAJECTORY = [[2.0 * (i + 1), 0.0, 0.0] for i in range(8)]


def json_plan(**changes: object) -> dict:
    body = {"frames": [base64.b64encode(image_bytes(i)).decode() for i in range(4)], "ego_status": EGO}
    return body | changes


# ----------------------------------------------------------------------------- schema-valid is accepted
def test_empty_base64_frames_are_outside_the_schema_and_refused_naming_the_frame(client):
    schema = client.get("/openapi.json").json()["components"]["schemas"]["PlanRequest"]
    frame = schema["properties"]["frames"]["items"]
    assert frame["minLength"] == 4 and frame["pattern"].startswith("^") and frame["format"] == "byte"
    response = client.post("/plan", json=json_plan(frames=[""] * 4))
    assert response.status_code == 422 and response.json()["error"]["field"] == "frames[0]"


def test_frames_of_any_size_down_to_one_pixel_are_planned(client):
    tiny = [image_bytes(i, (1, 1), "PNG") for i in range(3)] + [image_bytes(3, (1, 2))]
    response = client.post("/plan", files=frame_files(tiny), data=form(k=2))
    assert response.status_code == 200, response.text
    as_json = client.post("/plan", json=json_plan(frames=[base64.b64encode(b).decode() for b in tiny]))
    assert as_json.status_code == 200, as_json.text


def test_an_empty_cursor_is_the_first_page_and_a_cursor_is_digits(client):
    assert client.get("/simulate?cursor=").status_code == 200
    assert client.get("/simulate?cursor=0").json() == {"data": [], "next_cursor": None}
    for bad in ("abc", "1" * 19, "٣"):  # not digits, past SQLite's INTEGER, a non-ASCII digit
        response = client.get("/simulate", params={"cursor": bad})
        assert response.status_code == 422 and response.json()["error"]["field"] == "cursor", bad


def test_k_absent_or_null_takes_the_configured_default_in_both_variants(model):
    with make_client(model, default_k=3, warmup=False) as configured:
        by_json = configured.post("/plan", json=json_plan(k=None))
        by_form = configured.post("/plan", files=frame_files(), data={"ego_status": json.dumps(EGO)})
        assert len(by_json.json()["candidates"]) == len(by_form.json()["candidates"]) == 3


@pytest.mark.parametrize("k", ["3", True, 2.5, [3]])
def test_json_fields_have_their_schema_types_not_look_alikes(client, k):
    response = client.post("/plan", json=json_plan(k=k))
    assert response.status_code == 422 and response.json()["error"]["field"] == "k", k
    assert client.post("/plan", json=json_plan(k=2.0)).status_code == 200  # 2.0 is an integer in JSON


@pytest.mark.parametrize("text", ["2.5", "true", '"3"', "five", ""])
def test_a_multipart_field_holds_its_json_value_checked_by_the_same_rule(client, text):
    response = client.post("/plan", files=frame_files(), data={"ego_status": json.dumps(EGO), "k": text})
    assert response.status_code == 422 and response.json()["error"]["field"] == "k", text


def test_simulate_json_refuses_unknown_fields_like_its_form(client):
    frames = [base64.b64encode(image_bytes(i)).decode() for i in range(4)]
    response = client.post("/simulate", json={"frames": frames, "trajectory": TRAJECTORY, "colour": "red"})
    assert response.status_code == 422 and response.json()["error"]["field"] == "colour"


# ----------------------------------------------------------------------------- Allow on every path
def test_every_path_with_several_methods_allows_all_of_them(client):
    paths = client.get("/openapi.json").json()["paths"]
    several = {path: {m.upper() for m in ops} for path, ops in paths.items() if len(ops) > 1}
    assert "/simulate" in several and "/simulate/{job_id}" not in several
    for path, allowed in several.items():
        response = client.options(path)
        assert response.status_code == 405 and response.json()["error"]["code"] == "method_not_allowed"
        assert set(response.headers["Allow"].split(", ")) == allowed, path
    assert client.delete("/simulate/sim_x").headers["Allow"] == "GET"  # HEAD: FastAPI routes answer 405


# ----------------------------------------------------------------------------- headers before admission
def test_a_plan_without_a_body_is_a_4xx_even_with_a_deadline_no_one_could_meet(client):
    response = client.post("/plan", headers={"X-Deadline-Ms": "5e-324"})
    assert response.status_code == 415 and response.json()["error"]["field"] == "Content-Type"
    empty = client.post("/plan", headers={"X-Deadline-Ms": "5e-324", "Content-Type": "application/json"})
    assert empty.status_code == 422 and empty.json()["error"]["field"] == "body"
    with_body = client.post("/plan", json=json_plan(), headers={"X-Deadline-Ms": "5e-324"})
    assert with_body.status_code == 503 and with_body.json()["error"]["code"] == "deadline_unmeetable"


def test_a_malformed_request_is_a_4xx_while_the_service_is_not_ready(model):
    unstarted = TestClient(create_app(settings_for_tests(), model=model))  # lifespan not run
    assert unstarted.post("/plan", content=b"x", headers={"Content-Type": "text/plain"}).status_code == 415
    assert unstarted.post("/plan", files=frame_files(), data=form()).status_code == 503
    assert unstarted.get("/simulate").status_code == 503  # the queue is not open: not a 500


# ----------------------------------------------------------------------------- the schema states the rules
def test_the_schema_states_the_bounds_that_validation_enforces(model):
    app = create_app(settings_for_tests(simulation_max_steps=37), model=model)
    schema = app.openapi()
    components = schema["components"]["schemas"]
    ego = components["EgoStatusIn"]["properties"]
    assert ego["velocity"]["prefixItems"][0] == {"type": "number", "minimum": -60.0, "maximum": 60.0}
    k = components["PlanRequest"]["properties"]["k"]["anyOf"][0]
    assert (k["minimum"], k["maximum"]) == (1, 16)
    simulate = schema["paths"]["/simulate"]["post"]["requestBody"]["content"]
    steps_json = components["SimulateRequest"]["properties"]["steps"]["anyOf"][0]
    steps_form = simulate["multipart/form-data"]["schema"]["properties"]["steps"]
    assert steps_json["maximum"] == steps_form["maximum"] == 37  # the setting
    assert simulate["multipart/form-data"]["encoding"]["trajectory"] == {"contentType": "application/json"}
    plan_form = schema["paths"]["/plan"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert plan_form["schema"]["properties"]["ego_status"] == {"$ref": "#/components/schemas/EgoStatusIn"}
    deadline = next(p for p in schema["paths"]["/plan"]["post"]["parameters"] if p["in"] == "header")
    assert deadline["schema"]["exclusiveMinimum"] == 0 and "anyOf" not in deadline["schema"]
    assert "HTTPValidationError" not in json.dumps(schema)  # every 422 is the one error format
    assert schema["paths"]["/plan"]["post"]["responses"]["200"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/PlanResponse"
    }
