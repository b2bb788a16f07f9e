"""A real S3-compatible server on loopback for the fleet tests: moto's server (PyPI
`moto[server]`, with boto3), authentication on, so that a wrong key or signature is refused
as S3 refuses it.

Started by the tests as `python3 batch/tests/s3_server.py`. It listens on 127.0.0.1 on a free
port, creates one IAM user allowed `s3:*` and its access key (the first three requests, made
here before any other, are the only unauthenticated ones moto accepts), and the bucket
`freespace`, then prints one JSON line: {"endpoint", "key", "secret", "bucket"}. When moto or
boto3 is missing it prints {"skip": "..."} instead and exits 0. It serves until its standard
input closes (the test dropped it, or the test process ended, failed or was killed), so nothing
is left running.
"""

import json
import os
import sys

# Read by moto at import: requests after the first three must be signed by a known key.
os.environ["INITIAL_NO_AUTH_ACTION_COUNT"] = "3"
os.environ.setdefault("AWS_DEFAULT_REGION", "us-east-1")

try:
    import boto3
    from moto.server import ThreadedMotoServer
except ImportError as e:  # the tests skip, naming the install
    print(json.dumps({"skip": f"moto[server] and boto3 are not importable by {sys.executable} ({e}); pip install 'moto[server]' boto3"}), flush=True)
    sys.exit(0)


def _requote_signed_query() -> None:
    """moto 5 checks a signature against the request's query as decoded (prefix=runs/a/) where
    SigV4 signs it encoded (prefix=runs%2Fa%2F), so every signed listing of a prefix with a `/`
    fails; re-encode the query as SigV4 does before moto computes the signature it expects."""
    from urllib.parse import parse_qsl, quote

    from moto.iam import access_control

    original = access_control.IAMRequestBase._create_aws_request

    def create(self):  # type: ignore[no-untyped-def]
        request = original(self)
        path, _, query = request.url.partition("?")
        if query:
            pairs = parse_qsl(query, keep_blank_values=True)
            request.url = path + "?" + "&".join(f"{quote(k, safe='-_.~')}={quote(v, safe='-_.~')}" for k, v in pairs)
        return request

    access_control.IAMRequestBase._create_aws_request = create


def main() -> None:
    _requote_signed_query()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    boot = dict(endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id="bootstrap", aws_secret_access_key="bootstrap")
    iam = boto3.client("iam", **boot)
    iam.create_user(UserName="freespace")
    iam.put_user_policy(
        UserName="freespace",
        PolicyName="s3",
        PolicyDocument=json.dumps({"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]}),
    )
    k = iam.create_access_key(UserName="freespace")["AccessKey"]
    s3 = boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id=k["AccessKeyId"], aws_secret_access_key=k["SecretAccessKey"])
    s3.create_bucket(Bucket="freespace")
    print(json.dumps({"endpoint": endpoint, "key": k["AccessKeyId"], "secret": k["SecretAccessKey"], "bucket": "freespace"}), flush=True)
    # Serve until the parent closes our stdin (or dies).
    sys.stdin.buffer.read()
    server.stop()


if __name__ == "__main__":
    main()
