"""The published shapes of the InterUSS flight_planning v1 interface, as JSON Schema.

Written from the interface's OpenAPI (v0.6.0) for the fields this service
reads and answers: required fields, enums and the formats of ids and times.
Tests validate every request they send and every answer they get against them.
"""

from __future__ import annotations

FLIGHT_PLAN_ID = {"type": "string", "minLength": 36, "maxLength": 36,
                  "pattern": r"^[0-9a-fA-F]{8}\-[0-9a-fA-F]{4}\-4[0-9a-fA-F]{3}\-[8-b][0-9a-fA-F]{3}\-[0-9a-fA-F]{12}$"}
TIME = {"type": "object", "required": ["value", "format"],
        "properties": {"value": {"type": "string", "format": "date-time"}, "format": {"enum": ["RFC3339"]}}}
LATLNG = {"type": "object", "required": ["lat", "lng"],
          "properties": {"lat": {"type": "number", "minimum": -90, "maximum": 90},
                         "lng": {"type": "number", "minimum": -180, "maximum": 180}}}
ALTITUDE = {"type": "object", "required": ["value", "reference", "units"],
            "properties": {"value": {"type": "number", "minimum": -8000, "maximum": 100000},
                           "reference": {"enum": ["W84", "SFC", "Takeoff"]}, "units": {"enum": ["M"]}}}
VOLUME4D = {
    "type": "object", "required": ["volume"],
    "properties": {
        "volume": {"type": "object", "properties": {
            "outline_circle": {"type": "object", "properties": {
                "center": LATLNG,
                "radius": {"type": "object", "required": ["value", "units"],
                           "properties": {"value": {"type": "number", "exclusiveMinimum": 0},
                                          "units": {"enum": ["M"]}}}}},
            "outline_polygon": {"type": "object", "required": ["vertices"],
                                "properties": {"vertices": {"type": "array", "minItems": 3, "items": LATLNG}}},
            "altitude_lower": ALTITUDE, "altitude_upper": ALTITUDE}},
        "time_start": TIME, "time_end": TIME}}
FUNCTIONAL_STATE = {"enum": ["Nominal", "OffNominal", "Contingent", "NotSpecified"]}
PLANNING_RESULT = {"enum": ["Completed", "Rejected", "Failed", "NotSupported"]}
PLAN_STATUS = {"enum": ["NotPlanned", "Planned", "OkToFly", "OffNominal", "Closed"]}
ADVISORIES = {"enum": ["Unknown", "AtLeastOneAdvisoryOrCondition", "NoAdvisoriesOrConditions"]}

UPSERT_REQUEST = {
    "type": "object", "required": ["flight_plan", "execution_style", "request_id"],
    "properties": {
        "flight_plan": {"type": "object", "required": ["basic_information"], "properties": {
            "basic_information": {"type": "object", "required": ["usage_state"], "properties": {  # v0.6.0: uas_state optional
                "usage_state": {"enum": ["Planned", "InUse", "Closed"]},
                "uas_state": FUNCTIONAL_STATE,
                "area": {"type": "array", "items": VOLUME4D}}},
            "astm_f3548_21": {"type": "object", "properties": {"priority": {"type": "integer"}}}}},
        "execution_style": {"enum": ["Hypothetical", "IfAllowed", "InReality"]},
        "request_id": {"type": "string"}}}
UPSERT_RESPONSE = {
    "type": "object", "required": ["planning_result", "flight_plan_status"],
    "properties": {"planning_result": PLANNING_RESULT, "notes": {"type": "string"},
                   "flight_plan_status": PLAN_STATUS, "includes_advisories": ADVISORIES}}
DELETE_RESPONSE = UPSERT_RESPONSE
CLEAR_AREA_REQUEST = {"type": "object", "required": ["request_id", "extent"],
                      "properties": {"request_id": {"type": "string"}, "extent": VOLUME4D}}
CLEAR_AREA_RESPONSE = {
    "type": "object", "required": ["outcome"],
    "properties": {"outcome": {"type": "object", "properties": {
        "success": {"type": "boolean"}, "message": {"type": "string"}, "details": {"type": "object"}}}}}
STATUS_RESPONSE = {
    "type": "object", "required": ["status"],
    "properties": {"status": {"enum": ["Starting", "Ready"]},
                   "api_name": {"const": "Flight Planning Automated Testing Interface"},
                   "api_version": {"const": "v0.6.0"}}}
USER_NOTIFICATIONS_RESPONSE = {
    "type": "object", "required": ["user_notifications"],
    "properties": {"user_notifications": {"type": "array", "items": {
        "type": "object", "required": ["observed_at"],
        "properties": {"observed_at": TIME,
                       "conflicts": {"enum": ["Unknown", "None", "Single", "Multiple"]}}}}}}
