from setuptools import find_packages, setup

package_name = "pam_core"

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
    description="The ROS-free core of pam_ws: plant (1)-(6), references (74)-(75), error tracking, controllers (29)-(46), (76), (77), trial record, weight store. No rclpy.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [],
        # the built-in learning laws, found by name as any other package's (pam_core.plugins)
        "pam_ws.controllers": [
            "barrier = pam_core.ilc.controllers.barrier:BarrierController",
            "barrier_rim = pam_core.ilc.controllers.barrier_rim:ReferenceIndexedBarrierController",
            "pd_ilc = pam_core.ilc.controllers.pd_ilc:PdIlcController",
            "pd_ilc_fb = pam_core.ilc.controllers.pd_ilc:PdIlcFeedbackController",
            "pid = pam_core.ilc.controllers.pid:PidController",
        ],
    },
)
