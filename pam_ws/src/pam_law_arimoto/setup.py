from setuptools import find_packages, setup

package_name = "pam_law_arimoto"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="A learning law as a plugin: Arimoto's P-type iterative learning control with a forgetting "
                "factor, over a PD feedback.",
    license="Apache-2.0",
    entry_points={"pam_ws.controllers": [
        "arimoto = pam_law_arimoto.law:ArimotoController",
    ]},
)
