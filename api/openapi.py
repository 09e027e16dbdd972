"""flask-smorest wiring: the OpenAPI 3 document, problem+json error responses, 400 for malformed requests.

- ``Blueprint``: request validation errors are 400 (webargs' default is 422, which this API keeps for meshes
  that fail validation), and a ``multipart`` location that reads form fields and files together, documented
  as one ``multipart/form-data`` request body.
- ``ScaleScopeApi``: the documented error responses are ``application/problem+json`` :class:`api.schemas.Problem`.
"""

from __future__ import annotations

import http

import flask_smorest
from flask_smorest.utils import prepare_response
from webargs.flaskparser import FlaskParser
from werkzeug.datastructures import CombinedMultiDict
from werkzeug.routing import BaseConverter, ValidationError

from api import schemas
from api.problems import PROBLEM_CONTENT_TYPE
from api.state import key_required

BEARER = [{"bearerAuth": []}]
LOCATION = {"Location": {"schema": {"type": "string"}}}  # the header of a 201/202 answer


class ApiParser(FlaskParser):
    DEFAULT_VALIDATION_STATUS = 400
    __location_map__ = dict(multipart="load_multipart", **FlaskParser.__location_map__)

    def load_multipart(self, req, schema):
        """Form fields and files of a multipart body as one multidict (``file`` parts may repeat)."""
        return self._makeproxy(CombinedMultiDict([req.files, req.form]), schema)


class Blueprint(flask_smorest.Blueprint):
    ARGUMENTS_PARSER = ApiParser()
    DEFAULT_LOCATION_CONTENT_TYPE_MAPPING = {
        **flask_smorest.Blueprint.DEFAULT_LOCATION_CONTENT_TYPE_MAPPING,
        "multipart": "multipart/form-data",
    }


class ScaleScopeApi(flask_smorest.Api):
    ERROR_SCHEMA = schemas.Problem

    def _register_responses(self):
        # Same as flask-smorest's, with the problem+json media type for every error response.
        for status in http.HTTPStatus:
            response = {"description": status.phrase}
            if status >= 400:
                response["schema"] = self.ERROR_SCHEMA
            prepare_response(response, self.spec, PROBLEM_CONTENT_TYPE)
            self.spec.components.response(status.name, response, lazy=True)
        response = {"description": "Error (RFC 9457 problem document)", "schema": self.ERROR_SCHEMA}
        prepare_response(response, self.spec, PROBLEM_CONTENT_TYPE)
        self.spec.components.response("DEFAULT_ERROR", response, lazy=True)


def error_responses(blp: Blueprint, *statuses: int):
    """Document the error statuses a view produces (each a problem document)."""

    def decorator(func):
        for status in sorted(statuses, reverse=True):
            func = blp.alt_response(status, response=http.HTTPStatus(status).name)(func)
        return func

    return decorator


def get(blp: Blueprint, path: str, schema=None, *, query=None, errors: tuple[int, ...] = (), **response):
    """A read endpoint: ``GET path``, its ``query`` arguments (a schema, if any), the 200 response (``schema``, or
    ``description``/``content_type`` in ``response``) and the documented ``errors`` statuses, in the order
    flask-smorest needs them (the same as stacking ``route``, ``arguments``, ``response``, ``error_responses``)."""

    def decorator(func):
        func = blp.response(200, schema, **response)(error_responses(blp, *errors)(func))
        if query is not None:
            func = blp.arguments(query, location="query")(func)
        return blp.route(path, methods=["GET"])(func)

    return decorator


def keyed(blp: Blueprint, method: str, path: str, schema=None, *, body=None, location: str = "json", query=None,
          status: int = 200, errors: tuple[int, ...] = (), **response):
    """An endpoint behind a key (writes, and the search that computes a spectrum): ``method path``, a valid key
    before anything else (:func:`api.state.key_required`) documented as bearer security, its ``query`` and
    ``body`` arguments (schemas, if any; the body from ``location``), the ``status`` response (``schema``, and
    ``headers``/``description`` in ``response``) and the documented ``errors`` statuses, in the order flask-smorest
    needs them (the same as stacking ``route``, ``key_required``, ``doc(security=BEARER)``, ``arguments``,
    ``response``, ``error_responses``)."""

    def decorator(func):
        func = blp.response(status, schema, **response)(error_responses(blp, *errors)(func))
        if body is not None:
            func = blp.arguments(body, location=location)(func)
        if query is not None:
            func = blp.arguments(query, location="query")(func)
        return blp.route(path, methods=[method])(key_required(blp.doc(security=BEARER)(func)))

    return decorator


MAX_ID = 2**31 - 1  # PostgreSQL integer: a larger id in a path is a 404, never a database error


class IdConverter(BaseConverter):
    """``<id:name>``: a positive 32-bit integer id."""

    regex = r"[1-9][0-9]{0,9}"

    def to_python(self, value: str) -> int:
        number = int(value)
        if number > MAX_ID:
            raise ValidationError()
        return number

    def to_url(self, value) -> str:
        return str(int(value))


def id_param_schema(_converter) -> dict:
    return {"type": "integer", "minimum": 1, "maximum": MAX_ID}
