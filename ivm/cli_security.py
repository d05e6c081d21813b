"""``ivm certs`` (a CA and an identity's certificate per board, person and router; revocation) and ``ivm access``
(who may do what, as the router of a config would enforce it)."""

from __future__ import annotations

import argparse

from shared.certs import CERT_DAYS

from .cli_common import Command, add_zenoh_flags, arg, deploy_from


def cmd_access(args: argparse.Namespace) -> None:
    """Print the table of who may do what, rendered from the access rules the router of this config would use."""
    from shared.keys import Keys
    from shared.security import access_table
    deploy = deploy_from(args)
    if deploy.security is None:
        raise ValueError("access: not a secure deployment (no security: section): everything is allowed")
    revoked = deploy.security.revoked() if deploy.security.certs else []
    print(access_table(deploy.security, Keys(deploy.robot, deploy.prefix), revoked), end="")


def cmd_certs(args: argparse.Namespace) -> None:
    from shared.certs import default_ca_dir, make_certs, revoke
    if args.revoke:
        names = revoke(args.dir, args.revoke)
        print(f"ivm certs: {args.dir}/revoked.txt: {', '.join(names)}; the router refuses them once it reloads "
              "(kill -HUP its pid, or systemctl kill -s HUP ivm@router)")
        return
    ca_dir = args.ca_dir or default_ca_dir(args.dir)
    names = make_certs(args.dir, boards=args.board or [], hosts=args.host or [], days=args.days,
                       new_ca=args.new_ca, passwords=args.passwords, ca_dir=ca_dir, routers=args.fleet_router or [],
                       robots=args.robot or [], bases=args.base or [])
    print(f"ivm certs: {ca_dir}: ca.key, web-ca.key (keep them off the robot); {args.dir}: ca.pem, web-ca.pem and "
          f"for each identity NAME/ (mode 0700: NAME.pem, NAME.key"
          f"{', NAME.password' if args.passwords else ''}): {', '.join(names)}, and https/ (the web view's HTTPS)")
    files = "deploy/fleet/secure/base.yaml or robot.yaml" if args.robot or args.base else "deploy/secure/local.yaml"
    print(f"  start: IVM_CERTS={args.dir} ivm up -c {files};  rotate: run this again before "
          f"{args.days} days pass (--new-ca replaces the CA too)")


SECURITY_COMMANDS = [
    Command("certs", "a CA and a certificate and key per identity, for deploy/secure/ (mutual TLS)", cmd_certs, (
        arg("dir", help="deployment folder to write: ca.pem and a folder per identity"),
        arg("--ca-dir", metavar="DIR", help="where the CA keys are (kept if there) or go; outside the "
            "deployment folder (default: DIR-ca beside it)"),
        arg("--revoke", action="append", metavar="NAME",
            help="add an identity to DIR/revoked.txt (the router refuses it after a reload); repeat"),
        arg("--board", action="append", metavar="NAME",
            help="a camera board's identity (its cameras are set in security.boards); repeat for more"),
        arg("--robot", action="append", metavar="NAME[=HOST,...]",
            help="a fleet robot: its own identities NAME.router, NAME.memory, NAME.scorer, NAME.encoder, "
                 "NAME.uplink, NAME.operator, NAME.viewer (its router's certificate names HOST too); repeat"),
        arg("--base", action="append", metavar="NAME[=HOST,...]",
            help="a fleet's base station: NAME.router (its certificate names HOST too: the address the "
                 "robots dial), NAME.base, NAME.operator, NAME.viewer"),
        arg("--fleet-router", action="append", metavar="NAME",
            help="a fleet robot's router identity (serves its robot and joins the base's router: server and "
                 "client use); repeat for more"),
        arg("--host", action="append", metavar="HOST",
            help="another name or IP the router is reached at (the certificates always name 127.0.0.1 and "
                 "localhost); repeat for more"),
        arg("--days", type=int, default=CERT_DAYS,
            help=f"lifetime of the identities' certificates (default {CERT_DAYS})"),
        arg("--new-ca", action="store_true", help="replace the CA too (then every board needs new files)"),
        arg("--passwords", action="store_true",
            help="also NAME.password per identity and the router's users.txt (security.passwords: true)"),
    )),
    Command("access", "print who may do what in a secure deployment (the router's access rules)", cmd_access,
            (add_zenoh_flags,)),
]
